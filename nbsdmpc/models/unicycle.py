"""Seed 003's unicycle: state (x, y, heading chi), input (speed V, turn rate omega), fixed altitude.

Discretized exactly for inputs held over tau: the drone flies an arc of length V tau, turning by omega tau,
    x+ = x + V tau sinc(omega tau / 2) cos(chi + omega tau / 2),   chi+ = chi + omega tau
(and likewise y with sin). To first order in omega tau this is the seed's Euler map x+ = x + V cos(chi) tau.
The turn-radius limit uses the correct load-factor relation R_min = V^2 / (g sqrt(n_max^2 - 1)); the seed
writes V / (...), which is not a length. With R = V / |omega| it is the lateral-acceleration bound
|V omega| <= g sqrt(n_max^2 - 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from .base import LimitSpec, Model

GRAVITY = 9.81


def _sym_sinc(z: ca.SX) -> ca.SX:
    """sin(z)/z, smooth through 0 (Taylor branch near 0 keeps derivatives finite)."""
    return ca.if_else(ca.fabs(z) < 1e-4, 1 - z**2 / 6, ca.sin(z) / z)


def _np_sinc(z: np.ndarray) -> np.ndarray:
    return np.sinc(z / np.pi)  # numpy's sinc is sin(pi x)/(pi x)


@dataclass(frozen=True)
class Unicycle(Model):
    name: ClassVar[str] = "unicycle"
    state_names: ClassVar[tuple[str, ...]] = ("x", "y", "heading")
    input_names: ClassVar[tuple[str, ...]] = ("speed", "turn_rate")
    extra_columns: ClassVar[tuple[str, ...]] = ("heading", "speed", "turn_rate")
    LIMITS: ClassVar[dict[str, LimitSpec]] = {
        "v_min": LimitSpec(0.0, 0.0, 1e3, "minimum speed V_min (m/s)", strict=False),
        "v_max": LimitSpec(10.0, 0.0, 1e3, "maximum speed V_max (m/s)"),
        "dv_max": LimitSpec(2.0, 0.0, 1e3, "largest speed change per control step |V_k - V_k-1| (m/s)"),
        "omega_max": LimitSpec(1.0, 0.0, 100.0, "largest turn rate |omega| (rad/s)"),
        "n_max": LimitSpec(1.5, 1.0, 20.0, "maximum load factor n_max, sets the minimum turn radius"),
    }
    ORDERED: ClassVar[tuple[tuple[str, str], ...]] = (("v_min", "v_max"),)

    @property
    def lateral_accel_max(self) -> float:
        """g sqrt(n_max^2 - 1): the largest |V omega| (m/s^2), i.e. R_min = V^2 / this."""
        return GRAVITY * float(np.sqrt(self.limits["n_max"] ** 2 - 1.0))

    def sym_step(self, x: ca.SX, u: ca.SX) -> ca.SX:
        half_turn = u[1] * self.dt / 2
        arc = u[0] * self.dt * _sym_sinc(half_turn)
        return ca.vertcat(
            x[0] + arc * ca.cos(x[2] + half_turn),
            x[1] + arc * ca.sin(x[2] + half_turn),
            x[2] + u[1] * self.dt,
        )

    def sym_position(self, x: ca.SX, altitude: ca.SX) -> ca.SX:
        return ca.vertcat(x[0], x[1], altitude)

    def sym_path_constraints(self, x: ca.SX, u: ca.SX) -> list[tuple[ca.SX, float, float]]:
        a = self.lateral_accel_max
        return [(u[0] * u[1], -a, a)]

    def sym_terminal(self, x_end: ca.SX, u_last: ca.SX) -> list[tuple[ca.SX, float, float]]:
        return [(u_last[0], 0.0, 0.0)]  # V = 0 over the last interval: the plan ends at rest

    @property
    def accel_bound(self) -> float:
        """|V omega| (the arc's centripetal acceleration), bounded by V_max omega_max and the turn radius."""
        return min(self.limits["v_max"] * self.limits["omega_max"], self.lateral_accel_max)

    def hover_error(self) -> str | None:
        if self.limits["v_min"] > 0:
            return f"v_min = {self.limits['v_min']:g} > 0 cannot come to rest"
        return None

    def reach(self, x0: np.ndarray, altitude: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Each interval moves the drone along an arc no longer than |V| dt."""
        speed = max(abs(self.limits["v_min"]), abs(self.limits["v_max"]))
        centre = np.array([x0[0], x0[1], altitude])
        return np.tile(centre, (steps, 1)), speed * self.dt * np.arange(1, steps + 1)

    @property
    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lim = self.limits
        return (np.array([lim["v_min"], -lim["omega_max"]]), np.array([lim["v_max"], lim["omega_max"]]))

    @property
    def du_max(self) -> np.ndarray:
        return np.array([self.limits["dv_max"], np.inf])

    def step(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        states, inputs = np.atleast_2d(states), np.atleast_2d(inputs)
        half_turn = inputs[:, 1] * self.dt / 2
        arc = inputs[:, 0] * self.dt * _np_sinc(half_turn)
        mid = states[:, 2] + half_turn
        return np.column_stack(
            [states[:, 0] + arc * np.cos(mid), states[:, 1] + arc * np.sin(mid), states[:, 2] + 2 * half_turn]
        )

    def rollout(self, x0: np.ndarray, inputs: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
        """`Model.rollout` without a loop over the horizon: the heading and the positions are running sums of
        the steps' increments (np.cumsum adds in order, so the states equal those of `step`, bit for bit)."""
        x0 = np.asarray(x0, float)
        half_turn = inputs[:, :, 1] * self.dt / 2
        arc = inputs[:, :, 0] * self.dt * _np_sinc(half_turn)
        heading = np.cumsum(np.concatenate([x0[:, 2:3], 2 * half_turn], axis=1), axis=1)
        mid = heading[:, :-1] + half_turn
        columns = []
        for axis, moved in ((0, arc * np.cos(mid)), (1, arc * np.sin(mid))):
            parts = [moved] if drift is None else [moved, np.broadcast_to(drift[:, axis:axis + 1] * self.dt,
                                                                           moved.shape)]
            steps = np.stack(parts, axis=2).reshape(len(x0), -1)  # each step's move, then its drift carry
            columns.append(np.cumsum(np.concatenate([x0[:, axis:axis + 1], steps], axis=1), axis=1)[:, :: len(parts)])
        return np.stack([*columns, heading], axis=2)

    def positions(self, states: np.ndarray, altitude: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(states)
        out = np.empty((len(states), 3))
        out[:, :2], out[:, 2] = states[:, :2], altitude
        return out

    def velocities(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        states, inputs = np.atleast_2d(states), np.atleast_2d(inputs)
        v = inputs[:, 0]
        return np.column_stack([v * np.cos(states[:, 2]), v * np.sin(states[:, 2]), np.zeros(len(v))])

    def extra(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        return np.column_stack([np.atleast_2d(states)[:, 2], np.atleast_2d(inputs)])

    def brake(self, states: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        lb, ub = self.u_bounds
        speed = np.clip(np.atleast_2d(u_prev)[:, 0] - self.limits["dv_max"], lb[0], ub[0])
        return np.column_stack([speed, np.zeros(len(speed))])

    def pursuit(self, x0: np.ndarray, u_prev: np.ndarray, p_ref: np.ndarray) -> np.ndarray:
        """Turn toward the reference point and speed up when it lies ahead, within every limit."""
        lim, dt = self.limits, self.dt
        x, v = np.array(x0), float(u_prev[0])
        inputs = np.zeros((len(p_ref), 2))
        for h, target in enumerate(p_ref):
            d = target[:2] - x[:2]
            error = np.arctan2(np.sin(np.arctan2(d[1], d[0]) - x[2]), np.cos(np.arctan2(d[1], d[0]) - x[2]))
            wanted = min(lim["v_max"], np.linalg.norm(d) / dt) if abs(error) < np.pi / 2 else lim["v_min"]
            v = float(np.clip(wanted, v - lim["dv_max"], v + lim["dv_max"]))
            v = float(np.clip(v, lim["v_min"], lim["v_max"]))
            w_max = min(lim["omega_max"], self.lateral_accel_max / max(v, 1e-9))
            inputs[h] = [v, np.clip(error / dt, -w_max, w_max)]
            x = self.step(x, inputs[h])[0]
        return inputs

    def project_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """Clip the turn rate to the turn-radius limit |V omega| <= g sqrt(n_max^2 - 1)."""
        out = np.array(inputs, float)
        w_max = np.minimum(self.limits["omega_max"], self.lateral_accel_max / np.maximum(np.abs(out[..., 0]), 1e-9))
        out[..., 1] = np.clip(out[..., 1], -w_max, w_max)
        return out

    def initial_states(self, start: np.ndarray, towards: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(towards) - np.atleast_2d(start)
        heading = np.arctan2(d[:, 1], d[:, 0])
        return np.column_stack([start[:, 0], start[:, 1], heading])
