"""`nbsdmpc sweep`: success rate, computation time and path length over fleet sizes and random trials.

Trial t of fleet size N runs the scenario with N drones and seed = base seed + t (so random starts and
goals differ per trial and every trial is reproducible), through `simulate` and the run-directory
writer, so its figures come from the continuous-time checker. Success is the seeds' definition (Luis &
Schoellig's scripts): every drone within 5 cm of its goal at the end, no ellipsoidal distance below
r_min - 0.05 m in continuous time, and no failed solve. Computation time is the planner's wall time
summed over the whole transition. Rows go to sweep.csv as trials finish (the file is rewritten
atomically, sorted by N and trial); a trial that raises is a failed row with its error. A sweep
restarted on the same directory skips the trials its sweep.csv already holds. `density` (drones/m^3,
the workspace a cube of N / density) and `assignment` override the scenario file for every trial and are
recorded in the CSV; a directory holding other overrides is refused.

Executors: `process` (default; worker processes, never threads: Ipopt is not thread-safe), `serial`
(in this process) and `ray` (Ray tasks; optional extra). Each trial runs its planner in one process
(planner option workers = 1): the trials are the parallel unit.
"""

from __future__ import annotations

import csv
import math
import multiprocessing as mp
import os
import shutil
import signal
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nbsdmpc.errors import InputError, did_you_mean
from nbsdmpc.io.files import atomic_open
from nbsdmpc.ocp.parallel import import_ray, single_threaded_blas, start_ray
from nbsdmpc.problem.assignment import METHODS as ASSIGNMENT_METHODS

EXECUTORS = ("process", "serial", "ray")
GOAL_TOLERANCE_M = 0.05  # the seeds' "within 5 cm of its goal"
SEPARATION_SLACK_M = 0.05  # the seeds' "no distance below r_min - 0.05"
COLUMNS = ("scenario", "planner", "n_agents", "trial", "seed", "success", "arrived", "safe",
           "failed_solves", "min_separation_m", "final_error_max_m", "total_length_m", "energy_kj",
           "compute_time_s", "cpu_time_s", "wall_time_s", "error", "density", "assignment")
LEGACY_COLUMNS = COLUMNS[:-2]  # sweep.csv before --density / --assignment: read as without overrides
OVERRIDES = ("density", "assignment")  # blank: the scenario file's
TIME_COLUMNS = ("compute_time_s", "cpu_time_s", "wall_time_s")


@dataclass(frozen=True)
class TrialSpec:
    """One trial, picklable for worker processes and Ray tasks."""

    scenario: str  # a file path or a built-in name
    planner: str
    n_agents: int
    trial: int
    seed: int
    run_dir: str | None  # keep the run directory here; None: a temporary one, removed afterwards
    density: float | None = None  # drones/m^3 (scenario workspace.density); None: the file's
    assignment: str | None = None  # target assignment method; None: the file's


def run_trial(spec: TrialSpec) -> dict:
    """Simulate, write and check one trial; any exception becomes a failed row carrying the error."""
    from nbsdmpc.io import rundir
    from nbsdmpc.planners.base import make_planner
    from nbsdmpc.problem import scenario
    from nbsdmpc.sim.closed_loop import simulate

    start, cpu = time.perf_counter(), time.process_time()
    row = {"scenario": spec.scenario, "planner": spec.planner, "n_agents": spec.n_agents, "trial": spec.trial,
           "seed": spec.seed, **_overrides(spec.density, spec.assignment)}
    out = Path(spec.run_dir) if spec.run_dir else Path(tempfile.mkdtemp(prefix="nbsdmpc-trial-"))
    try:
        sc = scenario.load(spec.scenario, n_agents=spec.n_agents, seed=spec.seed, density=spec.density,
                           assignment=spec.assignment)
        result = simulate(sc, make_planner(spec.planner, workers=1), progress=False)
        cpu = time.process_time() - cpu
        if not result.complete:  # Ctrl-C inside the trial: stop the sweep, the trial stays to do
            raise KeyboardInterrupt
        values, report = rundir.write(result, out)
        row["cpu_time_s"] = cpu  # CPU time of the simulation, planner included: less sensitive to load
        row.update(_figures(sc, result, values, report))
        row["error"] = ""
    except Exception as exc:  # recorded, never lost: the sweep goes on
        row.update(success=False, error=_one_line(exc))
    finally:
        if spec.run_dir is None:
            shutil.rmtree(out, ignore_errors=True)
    row["wall_time_s"] = time.perf_counter() - start
    return _complete(row)


def _figures(sc, result, values: dict, report) -> dict:
    """The sweep's columns of one finished run."""
    from nbsdmpc.check.metrics import path_lengths

    failed = int(values["failed_local_solves"]) + result.invalid_inputs  # solves that failed, non-finite outputs
    final = float(values["final_tracking_error_max_m"])
    min_sep = report.min_separation_m
    arrived = bool(result.complete and final <= GOAL_TOLERANCE_M)
    safe = bool(min_sep >= sc.d_safe - SEPARATION_SLACK_M)
    return {"success": arrived and safe and failed == 0, "arrived": arrived, "safe": safe,
            "failed_solves": failed, "min_separation_m": float(min_sep) if math.isfinite(min_sep) else "",
            "final_error_max_m": final, "total_length_m": float(path_lengths(result).sum()),
            "energy_kj": float(values["energy_kj"]),
            "compute_time_s": float(sum(i.compute_time_s for i in result.infos))}


def _overrides(density: float | None, assignment: str | None) -> dict:
    """The CSV cells of the overrides: blank where the scenario file's value is used."""
    return {"density": "" if density is None else _cell(float(density)), "assignment": assignment or ""}


def _one_line(exc: BaseException) -> str:
    last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" at {Path(last[0].filename).name}:{last[0].lineno}" if last else ""
    return f"{type(exc).__name__}: {exc}{where}".replace("\n", " ")


def _complete(row: dict) -> dict:
    return {c: row.get(c, "") for c in COLUMNS}


# ---------------------------------------------------------------- the CSV: resume and atomic rewrites
def read_rows(path: Path, scenario: str, planners: tuple[str, ...], density: float | None = None,
              assignment: str | None = None) -> list[dict]:
    """The rows of an earlier sweep in the same directory (same scenario and overrides, planners among
    these), else []."""
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) not in (COLUMNS, LEGACY_COLUMNS):
            raise InputError(f"{path}: not a sweep.csv of this version; expected the header {','.join(COLUMNS)}")
        rows = [{**dict.fromkeys(OVERRIDES, ""), **row} for row in reader]
    wanted = _overrides(density, assignment)
    for row in rows:
        if row["scenario"] != scenario or row["planner"] not in planners:
            raise InputError(f"{path}: holds a sweep of {row['scenario']} with {row['planner']}; expected "
                             f"{scenario} with {', '.join(planners)} (use another --out)")
        if any(row[key] != wanted[key] for key in OVERRIDES):
            raise InputError(f"{path}: holds a sweep with density {row['density'] or 'of the file'}, assignment "
                             f"{row['assignment'] or 'of the file'}; expected density {wanted['density'] or 'of the file'}, "
                             f"assignment {wanted['assignment'] or 'of the file'} (use another --out)")
        row["n_agents"], row["trial"] = int(row["n_agents"]), int(row["trial"])
    return rows


def write_rows(path: Path, rows: list[dict]) -> None:
    with atomic_open(path) as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in sorted(rows, key=lambda r: (r["planner"], int(r["n_agents"]), int(r["trial"]))):
            writer.writerow({c: _cell(row[c]) for c in COLUMNS})


def _cell(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


# ---------------------------------------------------------------- executors
def _serial(specs: list[TrialSpec], workers: int, address: str | None):
    for spec in specs:
        yield run_trial(spec)


def _process(specs: list, workers: int, address: str | None, run=None, crashed=None):
    """Worker processes (fork where available, like nbsdmpc.ocp.parallel) running `run` (default run_trial) on
    each spec; a worker that dies is the row `crashed(spec, exc)`. Also serves `nbsdmpc table1`."""
    run, crashed = run or run_trial, crashed or _crashed
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
    try:
        futures = {pool.submit(run, spec): spec for spec in specs}
        for future in as_completed(futures):
            try:
                row = future.result()
            except Exception as exc:  # BrokenProcessPool: the worker crashed (e.g. a solver segfault)
                row = crashed(futures[future], exc)
            yield row
    finally:  # also on Ctrl-C in the parent: drop the queued trials, stop the running ones
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            if proc.is_alive():
                proc.terminate()


def _worker_init() -> None:
    """Workers leave Ctrl-C and SIGTERM to the parent, which stops them (the CLI's handlers are inherited).
    Several run at once: one BLAS thread each (parallel.single_threaded_blas)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    single_threaded_blas()


def _ray(specs: list[TrialSpec], workers: int, address: str | None):
    """Ray tasks on the Ray that parallel.start_ray started or connected to."""
    import ray

    task = ray.remote(num_cpus=1)(run_trial)
    pending = {task.remote(spec): spec for spec in specs}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        spec = pending.pop(done[0])
        try:
            row = ray.get(done[0])
        except Exception as exc:  # the task's worker died
            row = _crashed(spec, exc)
        yield row


def _crashed(spec: TrialSpec, exc: BaseException) -> dict:
    row = {**asdict(spec), **_overrides(spec.density, spec.assignment), "success": False,
           "error": f"worker died: {_one_line(exc)}"}
    return _complete(row)


RUNNERS = {"serial": _serial, "process": _process, "ray": _ray}


# ---------------------------------------------------------------- the sweep
@dataclass(frozen=True)
class SweepConfig:
    scenario: str
    planners: tuple[str, ...]  # every trial (N, t) runs with each of them, on the same seed
    agents: tuple[int, ...]
    trials: int
    executor: str = "process"
    address: str | None = None
    out: Path = Path("runs/sweep")
    seed: int | None = None  # base seed; None: the scenario file's
    density: float | None = None  # drones/m^3: the workspace is a cube of N / density (scenario workspace.density)
    assignment: str | None = None  # target assignment for every trial (hungarian, swap, fixed); None: the file's
    workers: int = 0  # parallel trials (0 = one per core)
    keep_runs: bool = False  # keep every trial's run directory under out/runs/
    progress: bool | None = None  # tqdm bar; None: on a TTY


def sweep(config: SweepConfig) -> list[dict]:
    """Run the trials not yet in out/sweep.csv, then write sweep.md and sweep.png; returns all rows."""
    from nbsdmpc.io.rundir import load_average

    base_seed = _validate(config)
    load_start = load_average()
    out = Path(config.out)
    csv_path = out / "sweep.csv"
    rows = read_rows(csv_path, config.scenario, config.planners, config.density, config.assignment)
    done = {(r["planner"], r["n_agents"], r["trial"]) for r in rows}
    specs = [TrialSpec(config.scenario, p, n, t, base_seed + t,
                       str(out / "runs" / p / f"N{n}" / f"trial{t:03d}") if config.keep_runs else None,
                       config.density, config.assignment)
             for n in config.agents for t in range(config.trials) for p in config.planners
             if (p, n, t) not in done]
    workers = min(config.workers or os.cpu_count() or 1, max(len(specs), 1))
    ray_started = config.executor == "ray" and bool(specs) and start_ray(config.address, workers)
    out.mkdir(parents=True, exist_ok=True)
    show = sys.stderr.isatty() if config.progress is None else config.progress
    try:
        with tqdm(total=len(specs), desc=f"sweep {','.join(config.planners)}", unit="trial", disable=not show) as bar:
            for row in RUNNERS[config.executor](specs, workers, config.address):
                rows.append(row)
                write_rows(csv_path, rows)
                bar.update()
    finally:
        wanted = [r for r in rows if r["n_agents"] in config.agents and r["trial"] < config.trials]
        summary = summarize(wanted, config.agents, config.planners)
        _write_report(out, config, base_seed, summary, wanted, load_start)
        if ray_started:
            import ray
            ray.shutdown()
    return wanted


def _validate(config: SweepConfig) -> int:
    """Bad input fails before any trial: scenario (at every N), planner, executor; returns the base seed."""
    from nbsdmpc.planners.base import planner_names
    from nbsdmpc.problem import scenario

    if config.executor not in EXECUTORS:
        raise InputError(f"--executor: unknown executor \"{config.executor}\""
                         f"{did_you_mean(config.executor, EXECUTORS)}; expected one of {', '.join(EXECUTORS)}")
    names = planner_names()
    for name in config.planners:
        if name not in names:
            raise InputError(f"--planner: unknown planner \"{name}\"{did_you_mean(name, names)}; "
                             f"expected one of {', '.join(names)}")
    if not config.planners or len(set(config.planners)) != len(config.planners):
        raise InputError(f"--planner: expected distinct planner names, got {','.join(config.planners)}")
    if not config.agents or len(set(config.agents)) != len(config.agents) or min(config.agents) < 1:
        raise InputError(f"--agents: expected distinct fleet sizes >= 1, got {list(config.agents)}")
    if config.trials < 1:
        raise InputError(f"--trials: expected an integer >= 1, got {config.trials}")
    if config.address and config.executor != "ray":
        raise InputError("--address: only with --executor ray")
    if config.executor == "ray":
        import_ray()
    if config.density is not None and not (isinstance(config.density, (int, float)) and math.isfinite(config.density)
                                           and config.density > 0):
        raise InputError(f"--density: expected a number of drones per m^3 > 0, got {config.density!r}")
    if config.assignment is not None and config.assignment not in ASSIGNMENT_METHODS:
        raise InputError(f"--assignment: unknown method \"{config.assignment}\""
                         f"{did_you_mean(str(config.assignment), ASSIGNMENT_METHODS)}; "
                         f"expected one of {', '.join(ASSIGNMENT_METHODS)}")
    base = None
    for n in config.agents:
        sc = scenario.load(config.scenario, n_agents=n, seed=config.seed, density=config.density,
                           assignment=config.assignment)
        base = sc.seed
    if base + config.trials > 2**32:
        raise InputError(f"--seed: base seed {base} + {config.trials} trials exceeds 2^32")
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    return base


# ---------------------------------------------------------------- summary, sweep.md, sweep.png
def summarize(rows: list[dict], agents: tuple[int, ...], planners: tuple[str, ...]) -> list[dict]:
    """Per planner and fleet size: trials, success / arrived / safe rates, failed solves, errors, means."""
    return [s for p in planners for n in agents
            if (s := _summary([r for r in rows if r["planner"] == p and r["n_agents"] == n], p, n))]


def _summary(group: list[dict], planner: str, n: int) -> dict | None:
    """The summary row of one planner at one fleet size; None without trials."""
    if not group:
        return None
    ran = [r for r in group if not r["error"]]

    def mean(key, rs=ran):
        values = [float(r[key]) for r in rs if r[key] not in ("", None)]
        return float(np.mean(values)) if values else None

    return {
        "planner": planner, "n_agents": n, "trials": len(group), "errors": len(group) - len(ran),
        "success_pct": 100.0 * sum(_true(r["success"]) for r in group) / len(group),
        "arrived_pct": 100.0 * sum(_true(r["arrived"]) for r in group) / len(group),
        "safe_pct": 100.0 * sum(_true(r["safe"]) for r in group) / len(group),
        "failed_solve_trials": sum(int(r["failed_solves"] or 0) > 0 for r in ran),
        "compute_time_s": mean("compute_time_s"),
        "compute_time_std_s": float(np.std([float(r["compute_time_s"]) for r in ran])) if ran else None,
        "cpu_time_s": mean("cpu_time_s"),
        "total_length_m": mean("total_length_m"), "energy_kj": mean("energy_kj"),
        "min_separation_m": mean("min_separation_m"),
        "worst_separation_m": min((float(r["min_separation_m"]) for r in ran if r["min_separation_m"] != ""),
                                  default=None),
    }


def _true(value) -> bool:
    return value is True or value == "true"


def _fmt(value, pattern: str) -> str:
    return "–" if value is None else pattern.format(value)


def _write_report(out: Path, config: SweepConfig, base_seed: int, summary: list[dict], rows: list[dict],
                  load_start: float | None) -> None:
    from nbsdmpc.io.files import atomic_write_text
    from nbsdmpc.io.rundir import load_average, load_note, versions

    v = versions()
    lines = [
        f"# Sweep: {config.scenario} with {', '.join(config.planners)}", "",
        f"- Fleet sizes {', '.join(map(str, config.agents))}; {config.trials} trials each (every planner flies "
        f"the same trials), trial t with seed {base_seed} + t; executor `{config.executor}`; written "
        f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}; {load_note(load_start, load_average())}.",
        f"- Overrides of the scenario file: {_override_note(config)}.",
        f"- Machine: {v['processor']}, {v['cpu_count']} cores, {v['platform']}; Python {v['python']}, "
        f"CasADi {v['casadi']}, nbsdmpc {v['nbsdmpc']}.",
        f"- Success (seeds 002/004): every drone within {GOAL_TOLERANCE_M * 100:.0f} cm of its goal at the end, "
        f"no ellipsoidal distance below r_min − {SEPARATION_SLACK_M} m in continuous time (the checker), "
        "and no failed solve. Computation time: the planner's wall time summed over the transition "
        "(trials running in parallel, or other work, share the cores, so it is an upper bound; CPU time: "
        "the trial's process CPU time, simulation included). Total length: Σ‖Δp‖ over "
        "the fleet.", "",
        "| planner | N | trials | success (%) | arrived (%) | safe (%) | trials with failed solves | errors | "
        "computation time (s) | CPU time (s) | total length (m) | energy (kJ) | min separation mean / worst (m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['planner']} | {s['n_agents']} | {s['trials']} | {s['success_pct']:.0f} | {s['arrived_pct']:.0f} | "
            f"{s['safe_pct']:.0f} | {s['failed_solve_trials']} | {s['errors']} | "
            f"{_fmt(s['compute_time_s'], '{:.2f}')} ± {_fmt(s['compute_time_std_s'], '{:.2f}')} | "
            f"{_fmt(s['cpu_time_s'], '{:.2f}')} | "
            f"{_fmt(s['total_length_m'], '{:.1f}')} | {_fmt(s['energy_kj'], '{:.3f}')} | "
            f"{_fmt(s['min_separation_m'], '{:.3f}')} / {_fmt(s['worst_separation_m'], '{:.3f}')} |")
    errors = [r for r in rows if r["error"]]
    if errors:
        lines += ["", "Trials that raised:", ""]
        lines += [f"- {r['planner']}, N = {r['n_agents']}, trial {r['trial']}: {r['error']}" for r in errors[:20]]
    if summary:
        lines += ["", "![success rate, computation time and total length per N](sweep.png)"]
    atomic_write_text(out / "sweep.md", "\n".join(lines) + "\n")
    if summary:
        _plot(summary, config, out / "sweep.png")


def _override_note(config: SweepConfig) -> str:
    parts = []
    if config.density is not None:
        parts.append(f"density {config.density:g} drones/m³ (workspace: a cube of N / density m³)")
    if config.assignment is not None:
        parts.append(f"assignment `{config.assignment}`")
    return "; ".join(parts) or "none"


def _plot(summary: list[dict], config: SweepConfig, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("success_pct", "success (%)"), ("compute_time_s", "computation time (s)"),
              ("total_length_m", "total length (m)")]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (key, label) in zip(axes, panels):
        for planner in config.planners:
            rows = [s for s in summary if s["planner"] == planner]
            ax.plot([s["n_agents"] for s in rows], [np.nan if s[key] is None else s[key] for s in rows], "o-",
                    label=planner)
        ax.set_xlabel("N (drones)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-5, 105)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{config.scenario} — {', '.join(config.planners)}")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
