"""Every drone's current plan, its shift to the next step, and the fallback when a solve fails.

    fallback: fly the drone's previous plan shifted by one step (its next planned input); once that
    plan is used up, brake within the limits (`Model.brake`). Every fallback is counted.
"""

from __future__ import annotations

import numpy as np

from .models import Model
from .ocp import LocalSolution


class Plans:
    """The plans of N drones over a horizon H (inputs and positions), shared by all MPC planners."""

    def __init__(self, model: Model, horizon: int, altitude: np.ndarray):
        self.model, self.H, self.altitude = model, horizon, np.asarray(altitude, float)
        self.n = len(self.altitude)
        self.inputs: np.ndarray | None = None  # (N, H, nu) last accepted plans
        self.positions: np.ndarray | None = None  # (N, H+1, 3)
        self.used = np.zeros(self.n, int)  # steps each plan has been flown without a new solve

    def shifted(self, states: np.ndarray) -> np.ndarray:
        """(N, H+1, 3) everyone's last plan moved to this step (times k..k+H), extrapolated at the end."""
        here = self.model.positions(states, self.altitude)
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

    def _fallback(self, i: int, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous plan shifted one step, or braking once it is used up (module docstring)."""
        self.used[i] += 1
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
