"""The run directory of DESIGN section 4.2, written atomically (temp file + rename).

trajectory.csv is written first, then checked by the independent checker from the file itself, so
metrics.json reports exactly what `nbsdmpc check DIR` finds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nbsdmpc.check import metrics, safety
from nbsdmpc.io import bargaining_log
from nbsdmpc.io.files import atomic_write_text
from nbsdmpc.io.trajectory import Trajectory, write_csv
from nbsdmpc.version import __version__
if TYPE_CHECKING:  # types only: Result.write calls this module
    from nbsdmpc.sim.closed_loop import Result


def write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=json_default) + "\n")


def versions() -> dict:
    """Library and machine versions recorded with every result."""
    from importlib.metadata import PackageNotFoundError, version

    import casadi
    import scipy
    try:
        daqp = version("daqp")
    except PackageNotFoundError:
        daqp = None
    return {"nbsdmpc": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "casadi": casadi.__version__, "daqp": daqp, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count()}


def load_average() -> float | None:
    """The 1-minute load average (None where the OS has none): shows whether timings shared the CPUs."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def load_note(start: float | None, end: float | None) -> str:
    """One line on the machine's load during a timed run, for reports."""
    if start is None or end is None:
        return "load average not available"
    cores = os.cpu_count() or 1
    busy = max(start, end) > cores + 0.5
    return (f"1-min load average {start:.1f} at start, {end:.1f} at end on {cores} cores"
            + ("; other jobs shared the CPUs, so compute times are upper bounds" if busy else ""))


def trajectory_of(result: Result) -> Trajectory:
    model = result.scenario.make_model()
    inputs = result.inputs
    held = np.concatenate([inputs, inputs[-1:]]) if len(inputs) else model.rest_inputs(result.scenario.n_agents)[None]
    extra = np.stack([model.extra(x, u) for x, u in zip(result.states, held)])
    return Trajectory(t=result.t, positions=result.positions, velocities=result.velocities, extra=extra,
                      extra_columns=model.extra_columns)


def run_info(result: Result) -> dict:
    """run.json without metrics: what ran, and what the checker needs to re-check the trajectory."""
    s = result.scenario
    return {
        "scenario": s.name, "planner": result.planner, "model": s.model_name, "dt": s.dt,
        "d_safe": s.d_safe, "downwash": s.downwash, "n_agents": s.n_agents, "seed": s.seed,
        "versions": versions(), "horizon": s.horizon, "duration": s.duration, "source": s.source,
        "complete": result.complete, "steps": int(len(result.t) - 1),
        "resumed_at": list(result.resumed_at),  # steps at which the run went on from a checkpoint
        "workspace": {"min": s.workspace_min.tolist(), "max": s.workspace_max.tolist()},
        "obstacles": [o.to_dict() for o in s.obstacles], "limits": dict(s.limits),
        "goal_tolerance": s.goal_tolerance, "assignment": s.assignment,
        "show_arrivals": list(result.reference.arrivals),
        "planner_settings": s.planner_settings(result.planner),
        "wind": dataclasses.asdict(s.wind) if s.wind is not None else None,
        "faults": dataclasses.asdict(s.faults),
    }


def write(result: Result, out: Path) -> tuple[dict, safety.SafetyReport]:
    """Write trajectory.csv, run.json, metrics.json, safety.json (+ bargaining.csv for NBS-DMPC, comm.csv
    under communication loss)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "trajectory.csv", trajectory_of(result))
    info = run_info(result)
    write_json(out / "run.json", {**info, "metrics": None})  # the checker reads it; metrics follow
    report = safety.check_run(out)
    logs = [i.log for i in result.infos if i.log is not None]
    if logs:
        bargaining_log.write_csv(out / "bargaining.csv", np.vstack(logs))
    ages = [(k, i.info_age) for k, i in enumerate(result.infos) if i.info_age is not None]
    if ages:  # age of information of the neighbour plans, per step
        atomic_write_text(out / "comm.csv", "step,info_age_mean_steps,info_age_max_steps,lost_pct\n" + "".join(
            f"{k},{a:.4g},{m},{lost:.4g}\n" for k, (a, m, lost) in ages))
    values = metrics.compute(result, report)
    write_json(out / "metrics.json", values)
    write_json(out / "safety.json", report.to_dict())
    write_json(out / "run.json", {**info, "metrics": values})
    return values, report


def json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
