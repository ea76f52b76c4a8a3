"""Closed-loop receding-horizon simulation: plan, apply the first input to the plant, log, repeat.

The plant is the model's exact discrete map, plus the drift of the scenario's wind (`disturbance.py`);
drones that dropped out (`faults.py`) fly the model's braking input whatever the planner says. Inputs a planner returns are checked: non-finite inputs
are replaced by the model's braking input and counted as solver failures; finite inputs are clipped to
the input box. With `[faults] reassign = true` the reference is rebuilt at each dropout step
(`reference.reassign`) and handed to the planner through its `set_reference`.
SIGINT/SIGTERM (KeyboardInterrupt) end the loop cleanly and the finished steps are kept. With a
`Checkpointing`, the loop saves itself between two steps every `every_s` seconds (a stop loses at most
that), resumes from a valid checkpoint instead of starting over, and deletes it once the run is complete
(`checkpoint.py`).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nbsdmpc.errors import InputError
from nbsdmpc.planners.base import Planner, StepInfo
from nbsdmpc.problem import reference as reference_mod
from nbsdmpc.problem.faults import hover_point
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario
from nbsdmpc.sim import checkpoint as checkpoint_mod
from nbsdmpc.sim.checkpoint import Checkpointing
from nbsdmpc.sim.plant import Plant, initial_conditions


_stop = {"requested": False}


def request_stop() -> None:
    """Ask the running simulation to stop after the current step (signal handlers call this: CasADi
    catches a KeyboardInterrupt raised during a solve and only reports a failed solve)."""
    _stop["requested"] = True


@dataclass(frozen=True)
class Result:
    """Everything a run produced. Row k of `inputs` was applied on [t_k, t_k+1)."""

    scenario: Scenario
    planner: str
    reference: Reference
    t: np.ndarray  # (K+1,)
    states: np.ndarray  # (K+1, N, nx)
    inputs: np.ndarray  # (K, N, nu)
    positions: np.ndarray  # (K+1, N, 3)
    velocities: np.ndarray  # (K+1, N, 3)
    references: np.ndarray  # (K+1, N, 3)
    infos: tuple[StepInfo, ...]
    complete: bool  # False when interrupted before the scenario's duration
    invalid_inputs: int  # planner outputs replaced because they were not finite
    winds: np.ndarray | None = None  # (K, N, 3) wind over each step (None: calm)
    active: np.ndarray | None = None  # (K+1, N) drones still in the show (None: all, no dropout)
    resumed_at: tuple[int, ...] = ()  # steps at which the run went on from a checkpoint
    earlier_wall_s: float = 0.0  # wall time of the run's sessions before the last resume (s)

    @cached_property
    def safety(self):
        """The continuous-time checker's SafetyReport on the trajectory as its run directory holds it
        (numbers through trajectory.csv's format): what `nbsdmpc check` finds on the written run."""
        from nbsdmpc.check import safety
        from nbsdmpc.io import rundir, trajectory
        info = json.loads(json.dumps(rundir.run_info(self), default=rundir.json_default))
        spec, _ = safety.run_spec(info, Path("run.json (in memory)"))
        return safety.check(trajectory.as_written(rundir.trajectory_of(self)), spec)

    @cached_property
    def metrics(self) -> dict:
        """The run's metrics (DESIGN 4.2), as metrics.json of its run directory would hold them."""
        from nbsdmpc.check.metrics import compute
        return compute(self, self.safety)

    def write(self, out: str | os.PathLike) -> dict:
        """Write the run directory (DESIGN 4.2) to `out`, checked again from the written trajectory.csv;
        its metrics."""
        from nbsdmpc.io import rundir
        return rundir.write(self, Path(out))[0]


def simulate(scenario: Scenario, planner: Planner, *, progress: bool | None = None,
             n_steps: int | None = None, checkpoint: Checkpointing | None = None) -> Result:
    """Run `planner` in closed loop for the scenario's duration (or `n_steps`), resuming `checkpoint`'s run."""
    model = scenario.make_model()
    n_steps = scenario.n_steps if n_steps is None else n_steps
    reassigning = scenario.faults.reassign and bool(scenario.faults.dropouts)
    if reassigning and not hasattr(planner, "set_reference"):
        raise InputError(f"{scenario.source}: faults.reassign: planner {planner.name} cannot follow a re-assigned "
                         "reference; expected reassign = false")
    key = checkpoint_mod.run_key(scenario, n_steps, planner) if checkpoint else None
    checkpoint = checkpoint if key else None
    loop = checkpoint_mod.load(checkpoint.path, key, checkpoint_mod.packages_of(planner)) if checkpoint else None
    if loop is None:
        loop = _start(scenario, model, planner)
    else:
        loop["resumed_at"] = (*loop["resumed_at"], loop["k"])
    planner, earlier = loop["planner"], loop["wall_s"]
    saver = checkpoint_mod.Saver(checkpoint, key, earlier, n_steps) if checkpoint else None
    show = sys.stderr.isatty() if progress is None else progress
    complete = True
    _stop["requested"] = False
    try:
        for k in tqdm(range(loop["k"], n_steps), desc=f"{scenario.name} [{planner.name}]", disable=not show,
                      unit="step", leave=False, initial=loop["k"], total=n_steps):
            _advance(scenario, model, loop, k, reassigning)
            if _stop["requested"]:
                raise KeyboardInterrupt
            if saver and saver.due() and k + 1 < n_steps:
                saver.save(loop)
    except KeyboardInterrupt:  # no checkpoint now: the stop may have come mid-step, in the planner's update
        complete = False
    finally:
        planner.close()
    if complete and checkpoint:
        checkpoint.path.unlink(missing_ok=True)
    return _result(scenario, planner.name, loop["reference"], model, loop["states"], loop["inputs"], loop["infos"],
                   complete, loop["invalid"], loop["winds"], loop["resumed_at"], earlier)


def _start(scenario: Scenario, model, planner: Planner) -> dict:
    """The loop's variables before step 0 (all a checkpoint holds), the planner reset for the run."""
    reference = reference_mod.build(scenario)
    x, u_prev = initial_conditions(scenario, model, reference)
    planner.reset(scenario, reference, np.random.default_rng(scenario.seed))
    return {"k": 0, "x": x, "u_prev": u_prev, "states": [x], "inputs": [], "infos": [], "invalid": 0, "winds": [],
            "plant": Plant(scenario, model), "planner": planner, "reference": reference,
            "out": np.zeros(scenario.n_agents, bool), "hover": np.zeros((scenario.n_agents, 3)),
            "resumed_at": (), "wall_s": 0.0}


def _advance(scenario: Scenario, model, loop: dict, k: int, reassigning: bool) -> None:
    """Control step k: plan, fly the plant, log (the loop's variables updated in place)."""
    planner, x, u_prev = loop["planner"], loop["x"], loop["u_prev"]
    if reassigning:
        before = loop["reference"]
        loop["reference"], loop["out"] = reassigned(scenario, model, before, k, x, u_prev, loop["out"], loop["hover"])
        if loop["reference"] is not before:
            planner.set_reference(loop["reference"])
    u, info = planner.step(k, x, u_prev)
    if _stop["requested"]:
        return
    x, u, bad, wind = loop["plant"].step(x, u_prev, u, scenario.faults.dropped(k * scenario.dt, scenario.n_agents))
    loop["invalid"] += bad
    if wind is not None:
        loop["winds"].append(wind)
    loop["states"].append(x)
    loop["inputs"].append(u)
    loop["infos"].append(info)
    loop.update(k=k + 1, x=x, u_prev=u)


def reassigned(scenario: Scenario, model, reference: Reference, k: int, x: np.ndarray, u_prev: np.ndarray,
               out: np.ndarray, hover: np.ndarray) -> tuple[Reference, np.ndarray]:
    """`[faults] reassign`: the reference after the drones that drop out at step k (if any; else the same
    object) and the drones out so far. `hover` (N, 3) gets the new ones' hover points. Used by simulate and
    by the PettingZoo env, so both follow the same re-assigned slots."""
    now = scenario.faults.dropped(k * scenario.dt, scenario.n_agents)
    new = now & ~out
    if not new.any():
        return reference, out
    altitude = scenario.starts[:, 2]
    hover[new] = hover_point(model, x[new], u_prev[new], altitude[new])
    reference = reference_mod.reassign(scenario, reference, k * scenario.dt, model.positions(x, altitude), now, hover)
    return reference, now


def _result(scenario, name, reference, model, states, inputs, infos, complete, invalid, winds, resumed_at=(),
            earlier_wall_s=0.0) -> Result:
    states = np.asarray(states)
    inputs = np.asarray(inputs).reshape(len(states) - 1, scenario.n_agents, model.nu)
    altitude = scenario.starts[:, 2]
    held = np.concatenate([inputs, inputs[-1:]]) if len(inputs) else model.rest_inputs(scenario.n_agents)[None]
    t = np.arange(len(states)) * scenario.dt
    velocities = np.stack([model.velocities(s, u) for s, u in zip(states, held)])
    wind = None
    if winds:  # logged velocities are ground velocities: the model's plus the wind's
        wind = np.asarray(winds)
        velocities = velocities + np.concatenate([wind, wind[-1:]])
    return Result(
        scenario=scenario, planner=name, reference=reference, t=t, states=states, inputs=inputs,
        positions=np.stack([model.positions(s, altitude) for s in states]),
        velocities=velocities, references=reference.positions(t), infos=tuple(infos), complete=complete,
        invalid_inputs=invalid, winds=wind,
        active=scenario.faults.active(t, scenario.n_agents) if scenario.faults.dropouts else None,
        resumed_at=tuple(resumed_at), earlier_wall_s=earlier_wall_s,
    )
