"""Wind acting on the plant: a constant wind plus seeded gusts, and the drift it causes.

Gusts are a first-order Gauss-Markov process per drone and axis (the Dryden spectrum's low-order form,
band-limited with correlation time tau):

    g_{k+1} = phi g_k + gust sqrt(1 - phi^2) e_k,   phi = exp(-dt / tau),   e_k ~ N(0, 1),

started stationary (g_0 ~ N(0, gust^2)), so gust is the standard deviation at every step. The wind is
w_k = speed + g_k, scaled down where |w_k| would exceed `max`. It carries the drone: over a control
step the position moves by w_k dt on top of the model's motion (a ground-velocity drift; the logged
velocities are ground velocities, model velocity + w_k). The unicycle flies level, so its wind is
horizontal. The generator is seeded by the scenario seed on a stream of its own, so one seed fixes
the wind and the planners' random choices independently. The planners never see w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WIND_STREAM = 0x57494E44  # "WIND": the wind's random stream, apart from the planners' rng


@dataclass(frozen=True)
class Wind:
    """The [wind] table: mean wind, gust strength and correlation time, the cap on |w|."""

    speed: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, constant mean wind
    gust: float = 0.0  # m/s, standard deviation of the gusts per axis
    gust_time: float = 2.0  # s, correlation time tau
    max: float = 5.0  # m/s, |w| never exceeds this


class WindField:
    """The wind every drone feels, step by step, reproducible from the scenario seed."""

    def __init__(self, wind: Wind, dt: float, n: int, seed: int, planar: bool):
        self.wind, self.dt, self.n = wind, dt, n
        self.axes = np.array([1.0, 1.0, 0.0 if planar else 1.0])
        self.phi = float(np.exp(-dt / wind.gust_time))
        self.rng = np.random.default_rng([seed, WIND_STREAM])
        self.gusts = wind.gust * self.rng.standard_normal((n, 3))

    def next(self) -> np.ndarray:
        """(N, 3) the wind over the coming control step; then the gusts advance one step."""
        w = (np.asarray(self.wind.speed) + self.gusts) * self.axes
        norm = np.linalg.norm(w, axis=1, keepdims=True)
        w = np.where(norm > self.wind.max, w * self.wind.max / np.maximum(norm, 1e-12), w)
        noise = self.rng.standard_normal((self.n, 3))
        self.gusts = self.phi * self.gusts + self.wind.gust * np.sqrt(1 - self.phi**2) * noise
        return w


def position_rows(model) -> list[int]:
    """State indices of the position coordinates the drift moves (x, y and, if modelled, z)."""
    return [model.state_names.index(a) for a in ("x", "y", "z") if a in model.state_names]


def drifted(model, states: np.ndarray, wind: np.ndarray) -> np.ndarray:
    """States after a control step with the wind's drift w dt added to the positions."""
    rows = position_rows(model)
    out = np.array(states, float)
    out[:, rows] += wind[:, : len(rows)] * model.dt
    return out
