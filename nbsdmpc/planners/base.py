"""The Planner protocol every planner implements, its per-step report, and the registry by name.

The built-in planners are listed by import path in BUILTIN_PLANNERS (imported only when chosen, so
the core never imports `baselines` up front); a third party adds one by declaring an entry point in
the group `nbsdmpc.planners`. A planner that can follow a reference rebuilt mid-run (`[faults] reassign`)
also has `set_reference(reference)`; runs that need it refuse planners without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Protocol

import numpy as np

from nbsdmpc.errors import InputError, did_you_mean

if TYPE_CHECKING:
    from nbsdmpc.problem.reference import Reference
    from nbsdmpc.problem.scenario import Scenario

ENTRY_POINT_GROUP = "nbsdmpc.planners"
BUILTIN_PLANNERS = {
    "nbs": "nbsdmpc.planners.nbs:NBSDMPC",
    "decentral": "baselines.decentralized:DecentralizedMPC",
    "central": "baselines.centralized:CentralizedMPC",
    "qp-dmpc": "baselines.qp_dmpc:QPDMPC",
    "qp-dmpc-hard": "baselines.qp_dmpc:QPDMPCHard",
    "bvc": "baselines.bvc:BVC",
    "scp": "baselines.scp:CentralizedSCP",
    "dec-scp": "baselines.scp:DecoupledSCP",
}


@dataclass(frozen=True)
class StepInfo:
    """What a planner reports for one control step."""

    compute_time_s: float  # wall time of the whole fleet's planning in this step
    agent_solve_s: np.ndarray  # (N,) time each agent's local solves took in this step
    solver_failures: int  # agents whose solve failed and that flew the fallback
    predictions: np.ndarray  # (N, H+1, 3) the plans' positions from this step on
    iterations: int = 1  # bargaining iterations (1 for non-iterative planners)
    failed_solves: int = 0  # local solves that failed in this step, whether or not a fallback flew
    detours: int = 0  # drones flying a detour of the deadlock rule in this step
    log: np.ndarray | None = None  # planners that bargain: rows of bargaining.csv (nbsdmpc.io.bargaining_log)
    info_age: tuple[float, int, float] | None = None  # comm. loss: mean, max age (steps) of neighbour plans, % lost
    infeasible: int = 0  # hard constraints: drones whose committed plans came closer than d_safe (planes relaxed)
    slack_m: float = 0.0  # hard constraints: the largest separation given up by those relaxed planes (m)
    rejected: int = 0  # hard constraints: solved plans not safe against every drone in reach (fallback flown)
    ir_fallbacks: int = 0  # NBS (nash rule): drones that would have lost by the bargain and flew their disagreement plan


class Planner(Protocol):
    name: str

    def reset(self, scenario: "Scenario", reference: "Reference", rng: np.random.Generator) -> None:
        """Prepare for a new run (build solvers once here)."""

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        """Inputs (N, nu) for control step k from the states (N, nx) and the inputs applied at k - 1."""

    def close(self) -> None:
        """Release worker processes."""


def _registry() -> dict[str, str]:
    """Planner name -> "module:Class"; plug-ins may not shadow a built-in name."""
    plugins = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    return {**plugins, **BUILTIN_PLANNERS}


def planner_names() -> list[str]:
    return sorted(_registry())


def planner_class(name: str) -> type:
    """The class registered as `name` (imported on demand; KeyError for an unknown name)."""
    module, _, attribute = _registry()[name].partition(":")
    return getattr(import_module(module), attribute)


def check_settings(tables: dict[str, dict], source: str) -> None:
    """Check every [planner.NAME] table of a scenario with its planner's `read_settings(table, where)`
    (InputError naming the file and key, with a did-you-mean for unknown keys), whichever planner runs;
    a plug-in without `read_settings` is checked only when it runs."""
    for name, table in tables.items():
        read = getattr(planner_class(name), "read_settings", None)
        if read is not None:
            read(dict(table), f"{source}: planner.{name}")


def make_planner(name: str, **options) -> Planner:
    """The planner registered as `name`; InputError with a did-you-mean for unknown names."""
    if name not in _registry():
        names = planner_names()
        raise InputError(f"--planner: unknown planner \"{name}\"{did_you_mean(name, names)}; "
                         f"expected one of {', '.join(names)}")
    return planner_class(name)(**options)
