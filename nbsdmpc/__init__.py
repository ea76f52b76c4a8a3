"""nbsdmpc: formation changes of drone swarms with Nash-bargaining distributed MPC.

The front door (DESIGN section 2):

    import nbsdmpc
    scenario = nbsdmpc.load_scenario("antipodal_circle", n_agents=4)
    result = nbsdmpc.simulate(scenario, planner="decentral", steps=30)
    result.metrics["min_separation_m"]      # by the continuous-time checker, in memory
    result.write("runs/x")                  # the run directory `nbsdmpc check` reads

The modules behind it load on first use, so `import nbsdmpc` stays quick.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from nbsdmpc.version import __version__

if TYPE_CHECKING:
    from nbsdmpc.planners.base import Planner
    from nbsdmpc.problem.scenario import Scenario
    from nbsdmpc.sim.closed_loop import Result

__all__ = ["__version__", "compare", "load_scenario", "simulate"]


def load_scenario(name_or_path: str | os.PathLike, n_agents: int | None = None, seed: int | None = None) -> Scenario:
    """A built-in scenario by name (`nbsdmpc scenarios` lists them) or a scenario file, optionally with
    another fleet size or seed; InputError naming the file and key when it is malformed."""
    from nbsdmpc.problem.scenario import load
    return load(name_or_path, n_agents=n_agents, seed=seed)


def simulate(scenario: Scenario | str, planner: str | Planner = "nbs", steps: int | None = None,
             progress: bool = False, checkpoint: str | os.PathLike | None = None, checkpoint_every_s: float = 300.0,
             **settings) -> Result:
    """Fly `planner` (a registered name, with `settings` overriding its [planner.<name>] table, or a
    Planner object) in closed loop for the scenario's duration or `steps` control steps; with `checkpoint`
    (a file), saved there every `checkpoint_every_s` seconds and resumed from it (docs/usage.md). The Result
    holds the trajectories, `metrics` and `safety` (the continuous-time checker) and `write(dir)`."""
    from pathlib import Path

    from nbsdmpc.planners.base import make_planner
    from nbsdmpc.sim.checkpoint import Checkpointing
    from nbsdmpc.sim.closed_loop import simulate as run
    if isinstance(scenario, (str, os.PathLike)):
        scenario = load_scenario(scenario)
    if isinstance(planner, str):
        planner = make_planner(planner, **settings)
    elif settings:
        raise TypeError("simulate: settings apply to a planner given by name, not to a Planner object")
    keep = Checkpointing(Path(checkpoint), checkpoint_every_s) if checkpoint is not None else None
    return run(scenario, planner, progress=progress, n_steps=steps, checkpoint=keep)


def compare(scenario: Scenario | str, planners: tuple[str, ...] = ("nbs", "central", "decentral"),
            out: str | os.PathLike | None = None, animate: bool = False, **settings) -> dict:
    """`nbsdmpc compare` from Python: run each planner on the scenario and write the comparison report
    (report.md, metrics.csv/json, figures, runs/) to `out` (default reports/<scenario>); the metrics of
    every planner by name. `settings` go to every planner (e.g. workers=1)."""
    from pathlib import Path

    from nbsdmpc.studies.compare import compare as run
    if isinstance(scenario, (str, os.PathLike)):
        scenario = load_scenario(scenario)
    out = Path("reports") / scenario.name if out is None else Path(out)
    return run(scenario, list(planners), out, animate=animate, options=settings)
