"""`nbsdmpc table1`: seed 003's Table 1 measured where drones interact, over seeds and fleet sizes.

The grid: scenarios (the family where drones must negotiate: crossing flows, head-on line swaps, the
antipodal circle, a denser star -> spiral) x fleet sizes (each scenario grown to N at constant slot
spacing and speed, `scenario.scaled_table`) x seeds (the start jitter of `agents.start.jitter`, a fraction
of d_safe, drawn from each seed: symmetric scenarios give a different draw per seed) x planner variants
(`VARIANTS`: NBS-DMPC, decentralized and centralized MPC, and the ablations). Every cell is one closed-loop
run judged by the continuous-time checker (`nbsdmpc.simulate`, in memory). Rows go to runs.csv as runs
finish (rewritten atomically); a restarted study skips the runs it holds, so the grid may span sessions, and
`merge` takes the runs of studies flown elsewhere (other machines or checkouts).
table.csv aggregates them (mean, sample std, 95 % t-interval); report.md sets seed 003's Table 1 beside
ours and states, from the numbers, where NBS-DMPC lands; table1.png plots the main metrics against N,
table1_bars.png as bars per planner.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
import os
import platform
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nbsdmpc.errors import InputError, did_you_mean
from nbsdmpc.io.files import atomic_open
from nbsdmpc.ocp.parallel import single_threaded_blas

FAMILY = ("crossing_flows", "line_swap", "antipodal_circle", "star_to_spiral_dense")
VARIANTS: dict[str, tuple[str, dict, str]] = {  # name -> (planner, settings overrides, what it is)
    "nbs": ("nbs", {}, "NBS-DMPC (nash rule, hard constraints: the defaults)"),
    "decentral": ("decentral", {}, "decentralized MPC (hard constraints)"),
    "central": ("central", {"warm_duals": True, "pair_penalty": True},
                "centralized MPC of the local MPC's costs, the sum of the Jhat_i (pair penalty included; Ipopt also "
                "started from the last multipliers)"),
    "nbs-fixed-sigma": ("nbs", {"bargaining": "seed", "sigma_update": "fixed"},
                        "relaxed Jacobi with sigma fixed: iterated best responses, no bargaining update"),
    "nbs-seed-rule": ("nbs", {"bargaining": "seed"}, "NBS-DMPC with seed 003's sigma update"),
    "nbs-penalty": ("nbs", {"collision": "penalty"}, "NBS-DMPC, collisions by penalty only (seed 003)"),
    "decentral-penalty": ("decentral", {"collision": "penalty"}, "decentralized MPC, penalty only"),
    "central-hard-only": ("central", {"warm_duals": True},
                          "centralized MPC without the pair penalty, collisions by the hard rows only (the planner's "
                          "default; this study's `central` until 2026-12-24)"),
}
GRID = tuple(v for v in VARIANTS if v != "central-hard-only")  # the default grid: that ablation flew at N = 50 only
# seed 003, Table 1 (N = 50-200, 10 runs): total energy kJ, tracking error m, collision rate %, s per step
SEED003 = {"central": (125.3, 0.15, 0.0, 12.5), "decentral": (142.8, 0.32, 2.1, 0.3), "nbs": (128.6, 0.18, 0.0, 1.2)}
METRICS = ("excess_energy_kj", "accel_sq_per_drone", "accel_mean", "energy_kj", "tracking_error_m",
           "collision_rate_pct", "min_separation_m", "compute_time_per_step_s", "success", "solver_failures",
           "bargaining_iterations_mean")
RUN_COLUMNS = ("scenario", "n_agents", "variant", "seed", *METRICS, "wall_time_s", "error")
TABLE_COLUMNS = ("scenario", "n_agents", "planner", "runs", "excess_energy_kj_mean", "excess_energy_kj_std",
                 "accel_sq_mean", "accel_mean_mean", "energy_kj_mean", "tracking_error_m_mean",
                 "tracking_error_m_std", "collision_rate_pct_mean", "min_separation_m_min",
                 "compute_time_per_step_s_mean", "success_share")


@dataclass(frozen=True)
class Cell:
    """One run of the grid, picklable for worker processes."""

    scenario: str
    n_agents: int
    variant: str
    seed: int
    jitter: float  # start jitter, fraction of d_safe
    steps: int | None = None  # None: the scenario's duration


@dataclass(frozen=True)
class Table1Config:
    scenarios: tuple[str, ...] = FAMILY
    agents: tuple[int, ...] = (50, 100, 200)
    seeds: int = 10  # seeds 0 .. seeds - 1
    variants: tuple[str, ...] = GRID
    central_max_agents: int = 50  # centralized MPC with every seed up to this N ...
    central_beyond: tuple[tuple[str, int, int], ...] = (("line_swap", 100, 3),)  # ... and (scenario, N, seeds) above
    jitter: float = 0.1  # x d_safe
    steps: int | None = None
    workers: int = 0  # parallel runs (0 = one per core)
    out: Path = Path("reports/table1")
    progress: bool | None = None
    merge: tuple[Path, ...] = ()  # runs.csv files of other studies (machines, worktrees) to take runs from
    fly: bool = True  # False: only rewrite the tables, report and figures from runs.csv
    checkpoint_every_s: float = 300.0  # each run saves itself to out/checkpoints/ this often (0: never)


def load(cell: Cell):
    """The cell's scenario: grown to N, with the start jitter of its seed."""
    from dataclasses import replace

    from nbsdmpc.problem import scenario
    sc = scenario.load(cell.scenario, n_agents=cell.n_agents, seed=cell.seed, scaled=True)
    if cell.jitter <= 0:
        return sc
    rng = np.random.default_rng((sc.seed, scenario.JITTER_STREAM))  # as agents.start.jitter draws it
    return replace(sc, starts=scenario.jittered(sc.starts, cell.jitter * sc.d_safe, rng, sc.make_model().planar,
                                                sc.d_safe, sc.downwash, sc.workspace_min, sc.workspace_max))


def checkpoint_path(out: Path, cell: Cell) -> Path:
    """Where the run of `cell` keeps its checkpoint while it flies."""
    return Path(out) / "checkpoints" / f"{cell.scenario}_{cell.n_agents}_{cell.variant}_seed{cell.seed}.pkl"


def run_cell(cell: Cell, study: Path | None = None, every_s: float = 300.0) -> dict:
    """Fly one cell (resuming its checkpoint in the `study` directory, if any, and keeping one there every
    `every_s` seconds; its wall time counts every session's);
    any exception becomes a row carrying the error (the study goes on). A run cut short by Ctrl-C or SIGTERM
    (the closed loop ends it cleanly) is no result: KeyboardInterrupt stops the study, and a restart flies
    the cell again, from its checkpoint."""
    from nbsdmpc import simulate

    start, earlier = time.perf_counter(), 0.0
    row = {"scenario": cell.scenario, "n_agents": cell.n_agents, "variant": cell.variant, "seed": cell.seed}
    checkpoint = checkpoint_path(study, cell) if study and every_s > 0 else None
    try:
        planner, overrides, _ = VARIANTS[cell.variant]
        result = simulate(load(cell), planner, steps=cell.steps, checkpoint=checkpoint, checkpoint_every_s=every_s,
                          workers=1, **overrides)
        if not result.complete:
            raise KeyboardInterrupt
        earlier = result.earlier_wall_s
        metrics = result.metrics
        row.update({k: metrics.get(k, "") for k in METRICS}, error="")
    except Exception as exc:  # recorded, never lost
        row.update(error=f"{type(exc).__name__}: {exc}".replace("\n", " "))
    row["wall_time_s"] = earlier + time.perf_counter() - start
    return {c: row.get(c, "") for c in RUN_COLUMNS}


def cells(config: Table1Config) -> list[Cell]:
    """The grid's runs: every scenario x N x seed x variant, but centralized MPC (hours a run above N = 50) only up
    to `central_max_agents` and in the `central_beyond` cells of the grid, with their fewer seeds."""
    beyond = {(s, n): seeds for s, n, seeds in config.central_beyond}
    return [Cell(s, n, v, seed, config.jitter, config.steps) for s in config.scenarios for n in config.agents
            for seed in range(config.seeds) for v in config.variants
            if VARIANTS[v][0] != "central" or n <= config.central_max_agents or seed < beyond.get((s, n), 0)]


def validate(config: Table1Config) -> None:
    """Bad input fails before any run: variants, sizes, seeds, and every scenario at every N."""
    for v in config.variants:
        if v not in VARIANTS:
            raise InputError(f'--variants: unknown variant "{v}"{did_you_mean(v, VARIANTS)}; '
                             f"expected some of {', '.join(VARIANTS)}")
    if not config.agents or min(config.agents) < 1 or len(set(config.agents)) != len(config.agents):
        raise InputError(f"--agents: expected distinct fleet sizes >= 1, got {list(config.agents)}")
    if config.seeds < 1:
        raise InputError(f"--seeds: expected an integer >= 1, got {config.seeds}")
    if not (0 <= config.jitter < 1e3):
        raise InputError(f"--jitter: expected a fraction of d_safe >= 0, got {config.jitter:g}")
    for s in config.scenarios:
        for n in config.agents:
            load(Cell(s, n, config.variants[0], 0, config.jitter))
    for s, n, _ in config.central_beyond:  # a misspelt scenario would silently fly nothing
        try:
            load(Cell(s, n, config.variants[0], 0, config.jitter))
        except InputError as exc:
            raise InputError(f"--central-beyond: {exc}") from None


def read_runs(path: Path, must_exist: bool = False) -> list[dict]:
    """The runs of a runs.csv (none when it does not exist, unless `must_exist`)."""
    if not path.exists():
        if must_exist:
            raise InputError(f"{path}: --merge: no such runs.csv")
        return []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != RUN_COLUMNS:
            raise InputError(f"{path}: not a runs.csv of this version; expected the header {','.join(RUN_COLUMNS)}")
        return [{**r, "n_agents": int(r["n_agents"]), "seed": int(r["seed"])} for r in reader]


def write_rows(path: Path, rows: list[dict], columns: tuple[str, ...]) -> None:
    with atomic_open(path) as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: _cell(row[c]) for c in columns})


def _cell(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.10g}" if math.isfinite(value) else ""
    return "" if value is None else str(value)


def run(config: Table1Config) -> list[dict]:
    """Take the `merge` files' runs the study lacks, fly the cells runs.csv does not hold yet (none unless
    `fly`), then write table.csv, report.md and the figures."""
    from nbsdmpc.io.rundir import load_average
    from nbsdmpc.sim.checkpoint import tidy

    validate(config)
    others = [read_runs(Path(p), must_exist=True) for p in config.merge]  # all read before anything is written
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "runs.csv"
    rows = read_runs(path)
    if others:
        rows = merged(rows, others)
        write_rows(path, sorted(rows, key=_order), RUN_COLUMNS)
    todo = unflown(config, rows) if config.fly else []
    load_start = load_average()
    workers = min(config.workers or os.cpu_count() or 1, max(len(todo), 1))
    show = sys.stderr.isatty() if config.progress is None else config.progress
    lines = config.progress is None and not show  # a log (nohup, CI): one line per finished run instead
    try:
        with tqdm(total=len(todo), desc="table1", unit="run", disable=not show) as bar:
            for done, row in enumerate(_runs(todo, workers, out, config.checkpoint_every_s), 1):
                rows.append(row)
                write_rows(path, sorted(rows, key=_order), RUN_COLUMNS)
                bar.update()
                if lines:
                    print(f"table1: {done}/{len(todo)} {finished(row)}", file=sys.stderr, flush=True)
    finally:
        tidy(out / "checkpoints")
        table = aggregate(rows)
        write_rows(out / "table.csv", table, TABLE_COLUMNS)
        (out / "report.md").write_text(report(table, rows, config, load_start, load_average()))
        if table:
            plot(table, out / "table1.png")
            bars(table, out / "table1_bars.png")
    return table


def finished(row: dict) -> str:
    """One run's line for a log: its cell, seed, and its wall time and outcome or its error (a row of a
    worker that died has no metrics nor wall time)."""
    cell = f"{row['scenario']} N = {row['n_agents']} {row['variant']} seed {row['seed']}"
    if row["error"]:
        return f"{cell}: {row['error']}"
    return (f"{cell}: {float(row['wall_time_s']):.0f} s, {float(row['collision_rate_pct']):g} % collided, "
            f"closest {float(row['min_separation_m']):.2f} m")


def _key(row: dict) -> tuple:
    return row["scenario"], int(row["n_agents"]), row["variant"], int(row["seed"])


def unflown(config: Table1Config, rows: list[dict]) -> list[Cell]:
    """The cells of the grid that `rows` hold no run of."""
    done = {_key(r) for r in rows}
    return [c for c in cells(config) if (c.scenario, c.n_agents, c.variant, c.seed) not in done]


def _rank(variant: str) -> int:
    """A variant's place in VARIANTS (the order of every table; unknown ones last)."""
    return list(VARIANTS).index(variant) if variant in VARIANTS else len(VARIANTS)


def _order(row: dict) -> tuple:
    """runs.csv's order: scenario, N, variant, seed."""
    return row["scenario"], int(row["n_agents"]), _rank(row["variant"]), int(row["seed"])


def merged(rows: list[dict], others: list[list[dict]]) -> list[dict]:
    """The study's runs plus those of `others` it lacks. A finished run is never replaced; a run that ended
    in an error is, by a finished run of the same cell and seed."""
    out = {_key(r): r for r in rows}
    for other in others:
        for r in other:
            held = out.get(_key(r))
            if held is None or (held["error"] and not r["error"]):
                out[_key(r)] = r
    return list(out.values())


def _runs(todo: list[Cell], workers: int, out: Path, every_s: float):
    """Rows of the cells as they finish: in this process, or in worker processes (never threads: Ipopt),
    stopped at once on Ctrl-C or SIGTERM (the sweep's pool; those runs resume from their last checkpoint).
    Every run has one BLAS thread, as the pool's workers do, so that its time per step compares with the
    other cells' however many studies share the cores (docs/performance.md, "BLAS threads")."""
    run = partial(run_cell, study=out, every_s=every_s)
    if workers <= 1:
        single_threaded_blas()
        yield from map(run, todo)
        return
    from nbsdmpc.studies.sweep import _process
    yield from _process(todo, workers, None, run=run, crashed=_crashed)


def _crashed(cell: Cell, exc: BaseException) -> dict:
    return {**dict.fromkeys(RUN_COLUMNS, ""), "scenario": cell.scenario, "n_agents": cell.n_agents,
            "variant": cell.variant, "seed": cell.seed, "error": f"worker died: {exc}"}


# ---------------------------------------------------------------- aggregation and report
def _floats(rows: list[dict], key: str) -> np.ndarray:
    values = [float(r[key]) for r in rows if r[key] not in ("", None)]
    return np.array(values, float)


def interval(x: np.ndarray) -> float:
    """Half-width of the 95 % t-interval of the mean (nan for fewer than 2 values)."""
    if len(x) < 2:
        return float("nan")
    from scipy.stats import t
    return float(t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def aggregate(rows: list[dict]) -> list[dict]:
    """table.csv: one row per scenario x N x variant over the runs without error."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if not r["error"]:
            groups.setdefault((r["scenario"], int(r["n_agents"]), r["variant"]), []).append(r)
    out = []
    for (s, n, v), group in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], _rank(kv[0][2]))):
        stat = {k: _floats(group, k) for k in METRICS if k != "success"}
        mean = lambda k: float(stat[k].mean()) if len(stat[k]) else float("nan")  # noqa: E731
        std = lambda k: float(stat[k].std(ddof=1)) if len(stat[k]) > 1 else float("nan")  # noqa: E731
        out.append({"scenario": s, "n_agents": n, "planner": v, "runs": len(group),
                    "excess_energy_kj_mean": mean("excess_energy_kj"), "excess_energy_kj_std": std("excess_energy_kj"),
                    "accel_sq_mean": mean("accel_sq_per_drone"), "accel_mean_mean": mean("accel_mean"),
                    "energy_kj_mean": mean("energy_kj"), "tracking_error_m_mean": mean("tracking_error_m"),
                    "tracking_error_m_std": std("tracking_error_m"),
                    "collision_rate_pct_mean": mean("collision_rate_pct"),
                    "min_separation_m_min": float(stat["min_separation_m"].min()) if len(stat["min_separation_m"])
                    else float("nan"),
                    "compute_time_per_step_s_mean": mean("compute_time_per_step_s"),
                    "success_share": float(np.mean([r["success"] in ("true", True) for r in group])),
                    "_ci": {k: interval(stat[k]) for k in ("excess_energy_kj", "tracking_error_m", "accel_sq_per_drone")}})
    return out


RIVALS = {"decentral": "decentralized MPC", "central": "centralized MPC",  # NBS-DMPC's rivals in the verdicts
          "central-hard-only": "centralized MPC without the pair penalty"}
ABLATIONS = {v: v.split("-")[0] for v in VARIANTS if "-" in v}  # ablation -> the planner it ablates


def _name(variant: str) -> str:
    return "NBS-DMPC" if variant == "nbs" else RIVALS.get(variant, f"`{variant}`")


def _count(n: int, noun: str) -> str:
    """'1 cell', '3 cells'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def verdicts(runs: list[dict], rival: str = "decentral", min_runs: int = 10, subject: str = "nbs",
             explain: bool = True) -> list[str]:
    """Where `subject` (NBS-DMPC) wins, ties and loses against `rival`, over the cells (scenario x N) in which both
    flew the same at least `min_runs` seeds (runs.csv rows): a seed fixes the start jitter, so the runs pair up,
    and the difference subject - rival is lower (a win) or higher where its 95 % t-interval over the seeds
    excludes 0, else a tie (no lines: no such cell)."""
    flown = {(r["scenario"], int(r["n_agents"]), r["variant"], int(r["seed"])): r for r in runs if not r["error"]}
    cells = {}
    for s, n, v, seed in flown:
        if v == subject and (s, n, rival, seed) in flown:
            cells.setdefault((s, n), []).append(seed)
    cells = {c: seeds for c, seeds in sorted(cells.items()) if len(seeds) >= min_runs}
    if not cells:
        return []
    out = [f"{_name(subject)} against {_name(rival)} in the {_count(len(cells), 'cell')} where both flew the same {min_runs} "
           "or more seeds" + (" (the difference per seed; lower or higher where its 95 % interval excludes 0, else a "
                              "tie):" if explain else ":")]
    for key, label in (("excess_energy_kj", "excess energy"), ("tracking_error_m", "tracking error")):
        outcome = {"lower": [], "tie": [], "higher": []}
        for (s, n), seeds in cells.items():
            diff = np.array([float(flown[s, n, subject, x][key]) - float(flown[s, n, rival, x][key]) for x in seeds])
            apart = abs(diff.mean()) > interval(diff)
            outcome["tie" if not apart else "lower" if diff.mean() < 0 else "higher"].append(f"{s} {n}")
        out.append(f"- {label}: " + "; ".join(f"{w} in {len(c)}" + (f" ({', '.join(c)})" if c else "")
                                              for w, c in outcome.items()))
    return out


def collisions(table: list[dict], variant: str = "nbs") -> str:
    """The cells in which `variant` collided, over all its runs in the table."""
    cells = [r for r in table if r["planner"] == variant]
    colliding = [f"{r['scenario']} {r['n_agents']}" for r in cells if float(r["collision_rate_pct_mean"]) > 0]
    return (f"{_name(variant)} collisions: {'none' if not colliding else 'in ' + ', '.join(colliding)} over "
            f"{_count(sum(int(r['runs']) for r in cells), 'run')} in {_count(len(cells), 'cell')}.")


def ablations(runs: list[dict], table: list[dict]) -> list[str]:
    """What each ablation changes against the planner it ablates, seed by seed, and where it collides."""
    out = []
    for v, planner in ABLATIONS.items():
        said = verdicts(runs, planner, subject=v, explain=False)
        if said:
            out += ["- " + said[0], *("  " + s for s in said[1:]),
                    "  - " + collisions(table, v)]
    return out


def still_to_fly(runs: list[dict], config: Table1Config) -> list[str]:
    """The runs of the invocation's grid that runs.csv does not hold, per cell, with the hours they should
    take: the mean wall time of the cell's runs, or, for a cell without one, of the same scenario and
    variant at the largest smaller N times (N / N')^2 (a run has ~N steps of ~N drones' solves)."""
    missing = Counter((c.scenario, c.n_agents, c.variant) for c in unflown(config, runs))
    if not missing:
        return []
    walls: dict[tuple, list[float]] = {}
    for r in runs:
        if not r["error"] and r["wall_time_s"] not in ("", None):
            walls.setdefault((r["scenario"], int(r["n_agents"]), r["variant"]), []).append(float(r["wall_time_s"]))
    lines = ["| scenario | N | variant | runs held | to fly | hours (estimate) |", "|---|---|---|---|---|---|"]
    total, unknown = 0.0, 0
    for (s, n, v), count in sorted(missing.items(), key=lambda kv: (kv[0][:2], _rank(kv[0][2]))):
        known = sorted(m for (s2, m, v2) in walls if s2 == s and v2 == v and m <= n)
        if known:
            hours = count * float(np.mean(walls[(s, known[-1], v)])) * (n / known[-1]) ** 2 / 3600
            total += hours
            text = f"{hours:.1f}" + ("" if known[-1] == n else f" (from N = {known[-1]})")
        else:
            unknown, text = unknown + count, "no run yet"
        lines.append(f"| {s} | {n} | {v} | {len(walls.get((s, n, v), []))} | {count} | {text} |")
    runs_left, grid = sum(missing.values()), {(c.scenario, c.n_agents, c.variant) for c in cells(config)}
    head = (f"{len(grid) - len(missing)} of the {len(grid)} cells of this invocation's grid hold all their runs; "
            f"{runs_left} runs are not in runs.csv yet; by the wall times measured so far "
            f"they take about {total:.0f} run-hours" + (f", plus {unknown} runs with no measured time" if unknown else "")
            + " (a cell without a run of its own is scaled from the same scenario and variant at a smaller N as N²).")
    return ["## Still to fly", "", head, "", *lines, ""]


def _pm(row: dict, key: str, column: str) -> str:
    """mean ± the 95 % interval's half-width, 3 significant digits."""
    mean, ci = row[column], row["_ci"][key]
    return f"{mean:.3g}" + ("" if math.isnan(ci) else f" ± {ci:.2g}")


def report(table: list[dict], runs: list[dict], config: Table1Config, load_start: float | None,
           load_end: float | None) -> str:
    """report.md: what ran, seed 003's Table 1, ours per scenario and N (`table`, aggregated from the `runs`), and
    what the numbers say."""
    from nbsdmpc.io.rundir import versions
    from nbsdmpc.version import __version__
    libraries = ", ".join(f"{k} {v}" for k, v in versions().items() if k in ("numpy", "scipy", "casadi", "daqp"))
    scenarios = list(dict.fromkeys(r["scenario"] for r in table))  # every cell runs.csv holds, not only this grid's
    agents = sorted({r["n_agents"] for r in table})
    variants = [v for v in VARIANTS if any(r["planner"] == v for r in table)]
    lines = ["# Seed 003's Table 1, measured where drones interact", "",
             "Regenerate: `nbsdmpc table1` (resumable: runs.csv holds the finished runs; the full grid takes days",
             "on 2 cores, so it spans sessions; `--merge` takes the runs of studies flown elsewhere, `--report-only`",
             "rewrites this report without flying). Every cell is one closed-loop run judged by the continuous-time",
             "checker; ± is the 95 % t-interval of the mean over the runs of the cell.", "",
             f"- runs held (runs.csv, from every invocation so far): scenarios {', '.join(scenarios)}; "
             f"N = {', '.join(map(str, agents))} (each grown at constant slot spacing and speed); variants "
             f"{', '.join(variants)}; seeds 0, 1, … per cell (the runs column counts them) with start jitter "
             f"{config.jitter:g} d_safe",
             f"- machine: {platform.machine()}, {os.cpu_count()} cores, {platform.platform()}; Python "
             f"{platform.python_version()}, nbsdmpc {__version__}, {libraries}; 1-min load {_load(load_start)} at the "
             f"start of the last invocation, {_load(load_end)} at its end (each run's wall time is in runs.csv; earlier "
             "invocations may have had other library versions or CPUs: docs/studies.md, reproducibility)",
             "- variants: " + "; ".join(f"`{v}`: {VARIANTS[v][2]}" for v in variants),
             "- figures: `table1.png` (excess energy and tracking error against N), `table1_bars.png` (the same as "
             "bars per planner; hatched: the planner collided in some run of the cell)", "",
             "## Seed 003's Table 1 (N = 50–200, 10 runs; its own set-up, not re-run here)", "",
             "| planner | total energy (kJ) | tracking error (m) | collision rate (%) | s per step |",
             "|---|---|---|---|---|"]
    for v, (e, t, c, s) in SEED003.items():
        lines.append(f"| {v} | {e} | {t} | {c} | {s} |")
    lines += ["", "## Where NBS-DMPC wins, ties and loses", ""]
    for rival in RIVALS:
        if said := verdicts(runs, rival):
            lines += [*said, ""]
    lines += [collisions(table), ""]
    lines += ["Hover dominates total energy here (a drone hovering for the run draws most of it), so the",
              "manoeuvre measures are the ones planners can differ on: excess energy (above hover), ∫‖a‖² dt",
              "per drone and mean ‖a‖ (docs/usage.md, Metrics).", ""]
    if said := ablations(runs, table):
        lines += ["## What each ablation contributes", "",
                  "Each ablation against the planner it ablates, seed by seed as above (lower: the ablation has less):", "",
                  *said, ""]
    lines += still_to_fly(runs, config)
    for s in scenarios:
        for n in agents:
            cell = [r for r in table if r["scenario"] == s and r["n_agents"] == n]
            if not cell:
                continue
            lines += [f"## {s}, N = {n}", "",
                      "| planner | runs | excess energy (kJ) | ∫‖a‖² dt per drone | mean ‖a‖ (m/s²) | energy (kJ) | "
                      "tracking error (m) | collision rate (%) | min separation (m) | s per step | success |",
                      "|---|---|---|---|---|---|---|---|---|---|---|"]
            for r in cell:
                lines.append(f"| {r['planner']} | {r['runs']} | {_pm(r, 'excess_energy_kj', 'excess_energy_kj_mean')} | "
                             f"{_pm(r, 'accel_sq_per_drone', 'accel_sq_mean')} | {r['accel_mean_mean']:.3f} | "
                             f"{r['energy_kj_mean']:.1f} | {_pm(r, 'tracking_error_m', 'tracking_error_m_mean')} | "
                             f"{r['collision_rate_pct_mean']:.2f} | {r['min_separation_m_min']:.2f} | "
                             f"{r['compute_time_per_step_s_mean']:.3f} | {100 * r['success_share']:.0f} % |")
            lines += [""] + findings(cell) + [""]
    return "\n".join(lines) + "\n"


def findings(cell: list[dict]) -> list[str]:
    """What the cell's numbers say about seed 003's claims, computed (no prose decided in advance)."""
    by = {r["planner"]: r for r in cell}
    out = []
    nbs, dec, cen = by.get("nbs"), by.get("decentral"), by.get("central")
    for key, label in (("excess_energy_kj_mean", "excess energy"), ("accel_sq_mean", "∫‖a‖² dt"),
                       ("tracking_error_m_mean", "tracking error")):
        if nbs and dec:
            change = 100 * (nbs[key] - dec[key]) / abs(dec[key]) if dec[key] else float("nan")
            text = f"- {label}: NBS-DMPC {nbs[key]:.4g} against decentralized {dec[key]:.4g} ({change:+.1f} %)"
            if cen:
                low, high = sorted((cen[key], dec[key]))
                text += (f", centralized {cen[key]:.4g}: NBS-DMPC {'lies' if low <= nbs[key] <= high else 'does not lie'}"
                         " between them")
            out.append(text + ".")
    if nbs:
        for v, r in by.items():
            if v.startswith("nbs-"):
                change = 100 * (r["excess_energy_kj_mean"] - nbs["excess_energy_kj_mean"]) / abs(nbs["excess_energy_kj_mean"]) \
                    if nbs["excess_energy_kj_mean"] else float("nan")
                out.append(f"- ablation `{v}`: excess energy {change:+.1f} % against NBS-DMPC, tracking error "
                           f"{r['tracking_error_m_mean']:.3f} m, collision rate {r['collision_rate_pct_mean']:.2f} %.")
        if cen and nbs["compute_time_per_step_s_mean"] > 0:
            out.append(f"- time per step, centralized / NBS-DMPC: {cen['compute_time_per_step_s_mean'] / nbs['compute_time_per_step_s_mean']:.1f}× "
                       "(measured in the same study; seed 003: 10×).")
        out.append(f"- NBS-DMPC collisions: {'none' if nbs['collision_rate_pct_mean'] == 0 else 'some'} in {nbs['runs']} runs "
                   f"(closest {nbs['min_separation_m_min']:.2f} m).")
    return out


def _load(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


COLOURS = {v: f"C{i}" for i, v in enumerate(VARIANTS)}  # one colour a variant in both figures
FIGURE_METRICS = (("excess_energy_kj_mean", "excess_energy_kj", "excess energy (kJ)"),  # (column, interval, label)
                  ("tracking_error_m_mean", "tracking_error_m", "tracking error (m)"))


def plot(table: list[dict], path: Path) -> None:
    """Excess energy and tracking error against N per scenario and planner (95 % intervals as error bars)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r["scenario"] for r in table})
    fig, axes = plt.subplots(2, len(scenarios), figsize=(4 * len(scenarios), 6), squeeze=False)
    for col, s in enumerate(scenarios):
        for row, (key, ci, label) in enumerate(FIGURE_METRICS):
            ax = axes[row][col]
            for v in VARIANTS:
                pts = sorted((r["n_agents"], r[key], r["_ci"][ci]) for r in table if r["scenario"] == s and r["planner"] == v)
                if pts:
                    n, y, e = zip(*pts)
                    ax.errorbar(n, y, yerr=np.nan_to_num(e), marker="o", capsize=3, label=v, color=COLOURS[v])
            ax.set_xlabel("N")
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(s)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bars(table: list[dict], path: Path) -> None:
    """Excess energy and tracking error as bars per planner, grouped by N, one column per scenario (95 %
    intervals as error bars; a hatched bar: the planner collided in some run of the cell)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    scenarios = sorted({r["scenario"] for r in table})
    variants = [v for v in VARIANTS if any(r["planner"] == v for r in table)]
    width = 0.8 / len(variants)
    fig, axes = plt.subplots(2, len(scenarios), figsize=(4.5 * len(scenarios), 6), squeeze=False)
    for col, s in enumerate(scenarios):
        sizes = sorted({r["n_agents"] for r in table if r["scenario"] == s})
        for row, (key, ci, label) in enumerate(FIGURE_METRICS):
            ax = axes[row][col]
            for b, v in enumerate(variants):
                cells = {r["n_agents"]: r for r in table if r["scenario"] == s and r["planner"] == v}
                for g, n in enumerate(sizes):
                    if n in cells:
                        r = cells[n]
                        x = g + (b - (len(variants) - 1) / 2) * width
                        hatch = "//" if r["collision_rate_pct_mean"] > 0 else None
                        ax.bar(x, r[key], width, yerr=np.nan_to_num(r["_ci"][ci]), capsize=2, color=COLOURS[v],
                               hatch=hatch)
            ax.set_xticks(range(len(sizes)), [f"N = {n}" for n in sizes])
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(s)
    handles = [Patch(color=COLOURS[v], label=v) for v in variants]
    handles.append(Patch(facecolor="white", edgecolor="black", hatch="//", label="collided in some run"))
    axes[0][0].legend(handles=handles, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
