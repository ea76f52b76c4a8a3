"""Every drone's current plan, its shift to the next step, the fallback when a solve fails, and the
deadlock rule.

    committed plan (hard collision constraints, `at_rest = True`): the previous plan's inputs shifted by
    one step, ended with the rest input (plans end at rest) and flown from the measured state. It is
    what the separating planes are built from and a feasible point of the next local problem.

    fallback: fly the committed plan (hard constraints; it is safe by construction and ends at rest).
    Without them: the previous plan shifted by one step (its next planned input); once that plan is used
    up, brake within the limits (`Model.brake`). Every fallback is counted.

    deadlock rule: a drone whose whole plan moves less than d_safe / 4 while its reference is more
    than d_safe ahead is stuck (drones head-on stop in front of each other, a local minimum of the
    planner's problem). For H steps its reference becomes a detour point 2 d_safe away, 45 degrees to
    the right of the direction to its reference (the right-hand rule); metrics use the true reference
    and count the drone-steps flown on a detour.
"""

from __future__ import annotations

import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.local import LocalSolution


class Plans:
    """The plans of N drones over a horizon H (inputs and positions), shared by all MPC planners."""

    def __init__(self, model: Model, horizon: int, altitude: np.ndarray, at_rest: bool = False):
        self.model, self.H, self.altitude = model, horizon, np.asarray(altitude, float)
        self.at_rest = at_rest  # plans end at rest: shift to the committed plan (module docstring)
        self.n = len(self.altitude)
        self.inputs: np.ndarray | None = None  # (N, H, nu) last accepted plans
        self.positions: np.ndarray | None = None  # (N, H+1, 3)
        self.used = np.zeros(self.n, int)  # steps each plan has been flown without a new solve
        self.committed: tuple[np.ndarray, ...] | None = None  # this step's (inputs, positions, states)

    def shifted(self, states: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
        """(N, H+1, 3) everyone's last plan moved to this step (times k..k+H): the committed plan when
        plans end at rest (flown with the wind estimate `drift`, m/s, if any), else extrapolated at the end."""
        here = self.model.positions(states, self.altitude)
        if self.at_rest:
            inputs = (np.repeat(self.model.rest_inputs(self.n)[:, None], self.H, axis=1) if self.inputs is None
                      else np.concatenate([self.inputs[:, 1:], self.model.rest_inputs(self.n)[:, None]], axis=1))
            flown = self._flown(states, inputs, drift)
            self.committed = inputs, self.model.positions(flown.reshape(-1, flown.shape[-1]),
                                                          np.repeat(self.altitude, self.H + 1)).reshape(
                self.n, self.H + 1, 3), flown
            return self.committed[1].copy()
        if self.positions is None:
            return np.repeat(here[:, None, :], self.H + 1, axis=1)
        old = self.positions
        tail = 2 * old[:, -1:] - old[:, -2:-1]
        shifted = np.concatenate([old[:, 1:], tail], axis=1)
        shifted[:, 0] = here
        return shifted

    def accept(self, states: np.ndarray, solutions: list[LocalSolution]) -> tuple[np.ndarray, int]:
        """Adopt the solutions as the new plans (fallback for failed ones); inputs to apply and failures."""
        inputs = np.zeros((self.n, self.model.nu))
        new_inputs = np.zeros((self.n, self.H, self.model.nu))
        new_positions = np.zeros((self.n, self.H + 1, 3))
        failures = 0
        for sol in solutions:
            i = sol.agent
            if sol.success:
                new_inputs[i], new_positions[i] = sol.inputs, sol.positions
                self.used[i] = 0
            else:
                failures += 1
                new_inputs[i], new_positions[i] = self._fallback(i, states[i])
            inputs[i] = new_inputs[i, 0]
        self.inputs, self.positions = new_inputs, new_positions
        return inputs, failures

    def _flown(self, states: np.ndarray, inputs: np.ndarray, drift: np.ndarray | None) -> np.ndarray:
        """(N, H+1, nx) states of every drone flying its inputs (N, H, nu) from its state."""
        return self.model.rollout(np.atleast_2d(states), inputs, drift)

    def _fallback(self, i: int, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The committed plan, or the previous plan shifted one step and braking once it is used up
        (module docstring)."""
        self.used[i] += 1
        if self.committed is not None:
            return self.committed[0][i], self.committed[1][i]
        if self.inputs is not None and self.used[i] < self.H:
            rest = self.inputs[i, 1:]
            inputs = np.vstack([rest, rest[-1:]]) if len(rest) else self.inputs[i]
        else:
            last = self.inputs[i, 0] if self.inputs is not None else self.model.rest_inputs(1)[0]
            inputs = np.zeros((self.H, self.model.nu))
            x, u = state[None], last[None]
            for h in range(self.H):
                u = self.model.brake(x, u)
                inputs[h] = u[0]
                x = self.model.step(x, u)
        return inputs, self.rollout(i, state, inputs)

    def rollout(self, i: int, state: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """(H+1, 3) positions of drone i flying `inputs` from `state`."""
        x = state[None]
        out = [x]
        for u in inputs:
            x = self.model.step(x, u[None])
            out.append(x)
        return self.model.positions(np.vstack(out), np.full(len(out), self.altitude[i]))


class Detours:
    """The deadlock rule of the module docstring, for any planner that tracks a reference."""

    def __init__(self, n: int, horizon: int, d_safe: float, dt: float, reference):
        self.H, self.d, self.dt, self.reference = horizon, d_safe, dt, reference
        self.until = np.full(n, -1)  # last step of each drone's detour
        self.point = np.zeros((n, 3))

    def update(self, k: int, here: np.ndarray, plan_positions: np.ndarray | None) -> None:
        """Start detours for the drones stuck in step k (`here`: their positions)."""
        if plan_positions is None:
            return
        ahead = self.reference.positions((k + self.H) * self.dt)[0] - here
        moving = np.linalg.norm(plan_positions[:, -1] - plan_positions[:, 0], axis=1)
        planned_for_reference = self.until < k - 1  # the last plan aimed at the true reference
        stuck = (moving < self.d / 4) & (np.linalg.norm(ahead, axis=1) > self.d) & planned_for_reference
        for i in np.flatnonzero(stuck):
            norm = np.linalg.norm(ahead[i, :2])
            direction = ahead[i, :2] / norm if norm > 0 else np.array([1.0, 0.0])
            right = np.array([direction[1], -direction[0]])
            self.point[i] = here[i]
            self.point[i, :2] += 2 * self.d * (direction + right) / np.sqrt(2)
            self.until[i] = k + self.H

    def apply(self, k: int, refs: np.ndarray) -> np.ndarray:
        """(H, N, 3) horizon references with the detouring drones' replaced by their detour points."""
        out = refs.copy()
        active = self.until >= k
        out[:, active] = self.point[active]
        return out

    def count(self, k: int) -> int:
        """How many drones fly a detour in step k."""
        return int(np.sum(self.until >= k))
