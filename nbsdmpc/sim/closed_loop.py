"""Closed-loop receding-horizon simulation: plan, apply the first input to the plant, log, repeat.

The plant is the model's exact discrete map, plus the drift of the scenario's wind (`disturbance.py`);
drones that dropped out (`faults.py`) fly the model's braking input whatever the planner says. Inputs a planner returns are checked: non-finite inputs
are replaced by the model's braking input and counted as solver failures; finite inputs are clipped to
the input box. With `[faults] reassign = true` the reference is rebuilt at each dropout step
(`reference.reassign`) and handed to the planner through its `set_reference`.
SIGINT/SIGTERM (KeyboardInterrupt) end the loop cleanly and the finished steps are kept.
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
             n_steps: int | None = None) -> Result:
    """Run `planner` in closed loop for the scenario's duration (or `n_steps`)."""
    model = scenario.make_model()
    reference = reference_mod.build(scenario)
    n_steps = scenario.n_steps if n_steps is None else n_steps
    x, u_prev = initial_conditions(scenario, model, reference)
    states, inputs, infos, invalid, winds = [x], [], [], 0, []
    plant = Plant(scenario, model)
    reassigning = scenario.faults.reassign and bool(scenario.faults.dropouts)
    if reassigning and not hasattr(planner, "set_reference"):
        raise InputError(f"{scenario.source}: faults.reassign: planner {planner.name} cannot follow a re-assigned "
                         "reference; expected reassign = false")
    planner.reset(scenario, reference, np.random.default_rng(scenario.seed))
    out, hover = np.zeros(scenario.n_agents, bool), np.zeros((scenario.n_agents, 3))
    show = sys.stderr.isatty() if progress is None else progress
    complete = True
    _stop["requested"] = False
    try:
        for k in tqdm(range(n_steps), desc=f"{scenario.name} [{planner.name}]", disable=not show,
                      unit="step", leave=False):
            if reassigning:
                before = reference
                reference, out = reassigned(scenario, model, reference, k, x, u_prev, out, hover)
                if reference is not before:
                    planner.set_reference(reference)
            u, info = planner.step(k, x, u_prev)
            if _stop["requested"]:
                raise KeyboardInterrupt
            x, u, bad, wind = plant.step(x, u_prev, u, scenario.faults.dropped(k * scenario.dt, scenario.n_agents))
            invalid += bad
            if wind is not None:
                winds.append(wind)
            states.append(x)
            inputs.append(u)
            infos.append(info)
            u_prev = u
    except KeyboardInterrupt:
        complete = False
    finally:
        planner.close()
    return _result(scenario, planner.name, reference, model, states, inputs, infos, complete, invalid, winds)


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


def _result(scenario, name, reference, model, states, inputs, infos, complete, invalid, winds) -> Result:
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
    )
