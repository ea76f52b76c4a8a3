"""The 3-D double integrator of seeds 000/002/004: state (p, v), input acceleration a, exact ZOH.

    p+ = p + h v + h^2/2 a,   v+ = v + h a
Box limits on velocity and acceleration per axis; the position box is the scenario's workspace.
The acceleration is the commanded net acceleration (gravity compensated by the autopilot).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from .base import LimitSpec, Model


@dataclass(frozen=True)
class DoubleIntegrator(Model):
    name: ClassVar[str] = "double_integrator"
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "z", "vx", "vy", "vz")
    input_names: ClassVar[tuple[str, ...]] = ("ax", "ay", "az")
    extra_columns: ClassVar[tuple[str, ...]] = ("ax", "ay", "az")
    LIMITS: ClassVar[dict[str, LimitSpec]] = {
        "v_max": LimitSpec(2.0, 0.0, 1e3, "largest velocity per axis |v_x|, |v_y|, |v_z| (m/s)"),
        "a_max": LimitSpec(1.0, 0.0, 1e3, "largest acceleration per axis |a_x|, |a_y|, |a_z| (m/s^2)"),
    }

    @property
    def v_max(self) -> float:
        return float(self.limits["v_max"]) * np.sqrt(3.0)

    def sym_step(self, x: ca.SX, u: ca.SX) -> ca.SX:
        h = self.dt
        return ca.vertcat(x[0:3] + h * x[3:6] + 0.5 * h**2 * u, x[3:6] + h * u)

    def sym_position(self, x: ca.SX, altitude: ca.SX) -> ca.SX:
        return x[0:3]

    def sym_terminal(self, x_end: ca.SX, u_last: ca.SX) -> list[tuple[ca.SX, float, float]]:
        return [(x_end[3:6], np.zeros(3), np.zeros(3))]  # v = 0 at the end of the horizon

    @property
    def accel_bound(self) -> float:
        """|a| <= sqrt(3) a_max (the box per axis)."""
        return float(np.sqrt(3.0) * self.limits["a_max"])

    def reach(self, x0: np.ndarray, altitude: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """p(t) = p0 + v0 t + dt^2 sum_h (t - h - 1/2) a_h, and the sum's weights add up to t^2 / 2: the
        ball around the coasting path with radius |a|max (t dt)^2 / 2 (the velocity bound is not used: the
        solver's iterates meet it only when linearized)."""
        t = self.dt * np.arange(1, steps + 1)
        x0 = np.asarray(x0)
        return x0[:3] + t[:, None] * x0[3:], self.accel_bound * t**2 / 2

    @property
    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.limits["a_max"]
        return np.full(3, -a), np.full(3, a)

    @property
    def x_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.limits["v_max"]
        inf = np.full(3, np.inf)
        return np.concatenate([-inf, np.full(3, -v)]), np.concatenate([inf, np.full(3, v)])

    def step(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        states, inputs = np.atleast_2d(states), np.atleast_2d(inputs)
        h = self.dt
        p, v = states[:, :3], states[:, 3:]
        return np.hstack([p + h * v + 0.5 * h**2 * inputs, v + h * inputs])

    def positions(self, states: np.ndarray, altitude: np.ndarray) -> np.ndarray:
        return np.atleast_2d(states)[:, 0:3].copy()

    def velocities(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        return np.atleast_2d(states)[:, 3:].copy()

    def extra(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        return np.atleast_2d(inputs).copy()

    def brake(self, states: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        a = self.limits["a_max"]
        return np.clip(-np.atleast_2d(states)[:, 3:] / self.dt, -a, a)

    def pursuit(self, x0: np.ndarray, u_prev: np.ndarray, p_ref: np.ndarray) -> np.ndarray:
        """A saturated PD law toward the reference: critically damped over about a second."""
        a_max, v_max = self.limits["a_max"], self.limits["v_max"]
        x = np.array(x0)
        inputs = np.zeros((len(p_ref), 3))
        for h, target in enumerate(p_ref):
            a = 4.0 * (target - x[:3]) - 4.0 * x[3:]
            a = np.clip(a, (-v_max - x[3:]) / self.dt, (v_max - x[3:]) / self.dt)
            inputs[h] = np.clip(a, -a_max, a_max)
            x = self.step(x, inputs[h])[0]
        return inputs

    def initial_states(self, start: np.ndarray, towards: np.ndarray) -> np.ndarray:
        start = np.atleast_2d(start)
        return np.hstack([start, np.zeros_like(start)])
