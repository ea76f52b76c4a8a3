"""The Model interface shared by every vehicle model: symbolic CasADi dynamics plus numpy helpers."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class LimitSpec:
    """One key of a model's `[limits]` table: default, allowed range (low < value <= high), meaning."""

    default: float
    low: float
    high: float
    doc: str
    strict: bool = True  # True: value must be > low; False: value >= low


@dataclass(frozen=True)
class Model(ABC):
    """A discrete-time vehicle model x+ = f(x, u) over one control period `dt`, built with CasADi SX.

    `f` is the exact discretization (inputs held constant over dt), so the plant, the planner and the
    continuous-time safety checker all describe the same motion. Positions are 3-D; models without a
    vertical state (the unicycle) fly at a fixed altitude per agent, passed as `altitude`.
    """

    dt: float
    limits: dict

    name: ClassVar[str]
    state_names: ClassVar[tuple[str, ...]]
    input_names: ClassVar[tuple[str, ...]]
    extra_columns: ClassVar[tuple[str, ...]]  # trajectory.csv columns after t,agent,x,y,z,vx,vy,vz
    LIMITS: ClassVar[dict[str, LimitSpec]]
    ORDERED: ClassVar[tuple[tuple[str, str], ...]] = ()  # pairs (low, high) of LIMITS keys with low <= high

    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def planar(self) -> bool:
        """True when the state has no altitude (it is a per-agent constant)."""
        return "z" not in self.state_names

    @property
    def v_max(self) -> float:
        """Largest speed the model can fly (m/s), used for reachability and reference timing."""
        return float(self.limits["v_max"])

    @cached_property
    def f(self) -> ca.Function:
        """The exact discrete dynamics as a CasADi Function f(x, u) -> x+."""
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        return ca.Function("f", [x, u], [self.sym_step(x, u)], ["x", "u"], ["x_next"])

    # ---- symbolic (CasADi) ----
    @abstractmethod
    def sym_step(self, x: ca.SX, u: ca.SX) -> ca.SX:
        """Symbolic exact step."""

    @abstractmethod
    def sym_position(self, x: ca.SX, altitude: ca.SX) -> ca.SX:
        """Symbolic 3-D position of state x."""

    def sym_path_constraints(self, x: ca.SX, u: ca.SX) -> list[tuple[ca.SX, float, float]]:
        """Constraints lb <= g(x, u) <= ub beyond the input box and rate limits (e.g. turn radius)."""
        return []

    @abstractmethod
    def sym_terminal(self, x_end: ca.SX, u_last: ca.SX) -> list[tuple[ca.SX, float, float]]:
        """Rows lb <= g <= ub that end a plan at rest (the safe invariant set of the hard collision
        constraints): from there the rest input `rest_inputs` keeps the drone where it is."""

    @property
    @abstractmethod
    def accel_bound(self) -> float:
        """Largest |acceleration| (m/s^2) within one control interval: bounds how far the motion between
        two samples strays from the straight line between them, accel_bound dt^2 / 8."""

    @abstractmethod
    def reach(self, x0: np.ndarray, altitude: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(steps, 3) centres and (steps,) radii of balls that hold the position after t = 1..steps control
        intervals from x0 for every input sequence in the box (no drift): which plane rows can bind."""

    def hover_error(self) -> str | None:
        """Why this model cannot come to rest with its limits (None when it can)."""
        return None

    # ---- bounds ----
    @property
    @abstractmethod
    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Input box (lb, ub)."""

    @property
    def x_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """State box (lb, ub), inf where unbounded (the workspace is a penalty, not a bound)."""
        return np.full(self.nx, -np.inf), np.full(self.nx, np.inf)

    @property
    def du_max(self) -> np.ndarray:
        """Per-step bound on |u_k - u_{k-1}|, inf where unbounded."""
        return np.full(self.nu, np.inf)

    # ---- numeric (numpy, vectorized over agents) ----
    @abstractmethod
    def step(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """(N, nx) next states; equals `f` row by row."""

    def rollout(self, x0: np.ndarray, inputs: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
        """(B, H+1, nx) the states of inputs (B, H, nu) flown from x0 (B, nx), each step then carried by
        drift (B, 3) m/s times dt on the position coordinates (the wind estimate; None: none), as `step`."""
        rows = [self.state_names.index(a) for a in ("x", "y", "z") if a in self.state_names]
        x, states = np.asarray(x0, float), [np.asarray(x0, float)]
        for h in range(inputs.shape[1]):
            x = self.step(x, inputs[:, h])
            if drift is not None:
                x[:, rows] += drift[:, : len(rows)] * self.dt
            states.append(x)
        return np.stack(states, axis=1)

    @abstractmethod
    def positions(self, states: np.ndarray, altitude: np.ndarray) -> np.ndarray:
        """(N, 3) positions."""

    @abstractmethod
    def velocities(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """(N, 3) velocities at the start of the interval in which `inputs` are applied."""

    @abstractmethod
    def extra(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """(N, len(extra_columns)) model-specific columns of trajectory.csv."""

    @abstractmethod
    def brake(self, states: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Last-resort input when a planner has no usable plan: slow down within the limits."""

    @abstractmethod
    def initial_states(self, start: np.ndarray, towards: np.ndarray) -> np.ndarray:
        """(N, nx) states at rest at `start` (N, 3), facing `towards` where the model has a heading."""

    @abstractmethod
    def pursuit(self, x0: np.ndarray, u_prev: np.ndarray, p_ref: np.ndarray) -> np.ndarray:
        """(H, nu) inputs of a simple feedback law chasing p_ref (H, 3): an initial guess for the NLP."""

    def project_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """(..., nu) inputs moved into the limits that are not a box (identity by default)."""
        return inputs

    def rest_inputs(self, n: int) -> np.ndarray:
        """(n, nu) the input 'at rest', u_{-1} for the first rate constraint."""
        lb, ub = self.u_bounds
        return np.tile(np.clip(np.zeros(self.nu), lb, ub), (n, 1))
