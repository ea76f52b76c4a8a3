"""`nbsdmpc bench`: the planners' compute times measured in one run, on one machine.

The fleet is seed 003's star -> spiral show scaled to N drones: the formations' lengths, the workspace
and the duration of the formation change grow with N / 100 (the spin shrinks by as much), so slots stay
as far apart (the star and the spiral are curves) and drones fly as fast as at N = 100; the neighbours per drone, and so the local
problems, stay alike as N grows. Each planner flies the first `steps` control steps of it in
closed loop, one planner at a time with its own worker processes; every run is kept as a checked run
directory under runs/, with the peak memory of the process tree (`nbsdmpc.studies.memory`). The largest shows fly again
on Ray actors (a local Ray with `ray_workers` CPUs) to measure the cluster path: its overhead per step against
the local process pool, and that it flies the same trajectories. The dense case is a full antipodal swap (`antipodal_swap`): N drones on a circle
fly to the opposite point, all meeting in the middle. The QP planners of seeds 002/004 are timed on full
`random_transition` transitions when they are installed.
"""

from __future__ import annotations

import platform
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nbsdmpc.errors import InputError  # noqa: E402
from nbsdmpc.io import rundir  # noqa: E402
from nbsdmpc.ocp.gn_sqp import compiler  # noqa: E402
from nbsdmpc.planners.base import make_planner, planner_names  # noqa: E402
from nbsdmpc.problem.scenario import Scenario, from_dict, load, resolve  # noqa: E402
from nbsdmpc.sim.closed_loop import Result, simulate  # noqa: E402
from nbsdmpc.studies.memory import PeakMemory  # noqa: E402

BENCH_SCENARIO = "star_to_spiral"
SWAP_SCENARIO = "antipodal_circle"
QP_SCENARIO = "random_transition"
TAU_S = 0.1  # the control period the real-time goal refers to (seed 003)
ABLATIONS = (  # NBS-DMPC with one setting changed: what each choice costs or saves
    ("one process (workers = 1)", {"workers": 1}),
    ("Ipopt (solver = ipopt; the default before GN-SQP)", {"solver": "ipopt"}),
    ("Ipopt, tol 1e-4 (default 1e-6)", {"solver": "ipopt", "tol": 1e-4}),
    ("GN-SQP in CasADi's virtual machine (codegen = off)", {"codegen": "off"}),
    ("penalty only (collision = penalty; the default before the hard constraints)", {"collision": "penalty"}),
    ("seed 003's bargaining rule (bargaining = seed)", {"bargaining": "seed"}),
)


@dataclass(frozen=True)
class BenchSettings:
    agents: tuple[int, ...] = (25, 50, 100, 200, 400, 1000)  # NBS-DMPC and decentralized MPC
    central_agents: tuple[int, ...] = (10,)  # centralized MPC (one NLP over all drones; N = 25 takes > 15 min)
    qp_agents: tuple[int, ...] = (50, 100, 200)  # QP DMPC planners, full transitions
    swap_agents: tuple[int, ...] = (100,)  # NBS-DMPC and decentralized MPC, antipodal swaps
    swap_steps: int | None = None  # closed-loop steps of a swap (None: the whole swap)
    steps: int = 200  # closed-loop steps per run (star_to_spiral: drones meet from about step 100)
    ablation_agents: int = 100  # N of the ABLATIONS runs (only when it is one of `agents`)
    workers: int | None = None  # worker processes per planner (None: each planner's default)
    ray_agents: tuple[int, ...] = (1000,)  # shows flown again on Ray actors (each must be one of `agents`)
    ray_workers: int = 2  # Ray actors (= CPUs of the local Ray)
    ablations: tuple = ABLATIONS  # (label, planner options) of the ablation runs


def scaled_show(n: int) -> Scenario:
    """star_to_spiral with n drones at constant slot spacing (scenario.scaled_table)."""
    return load(BENCH_SCENARIO, n_agents=n, scaled=True)


def antipodal_table(n: int) -> dict:
    """The antipodal_circle table with n drones: the circle grown so the starts are >= 2 d_safe apart, the
    workspace 60 m beyond it, the slots due after crossing the diameter at 8 m/s plus 5 s (>= 20 s), then
    max(20, N / 2) s to settle (measured at N = 100: 20 s left 84 of the drones still leaving the jam)."""
    raw = tomllib.loads(resolve(SWAP_SCENARIO).read_text())
    radius = max(50.0, n * 2 * raw["safety"]["d_safe"] / (2 * np.pi) * 1.05)
    raw["agents"] = {"count": n, "start": {"pattern": "circle", "radius": radius, "altitude": 100.0}}
    raw["show"][0]["formation"]["radius"] = radius
    raw["workspace"] = {"min": [-radius - 60, -radius - 60, 0.0], "max": [radius + 60, radius + 60, 200.0]}
    raw["show"][0]["at"] = max(20.0, 2 * radius / 8.0 + 5)
    raw["duration"] = raw["show"][0]["at"] + max(20.0, 0.5 * n)  # the jam in the middle takes longer to clear
    return raw


def antipodal_swap(n: int) -> Scenario:
    """`antipodal_table(n)` loaded."""
    return from_dict(antipodal_table(n), source=f"{resolve(SWAP_SCENARIO)} (antipodal swap of N = {n})")


def timed_run(planner: str, scenario: Scenario, steps: int | None, out: Path, options: dict) -> tuple[dict, np.ndarray]:
    """Fly one planner, write its checked run directory; its compute times, peak memory and results, and the
    flown positions (K+1, N, 3)."""
    with PeakMemory() as memory:
        result = simulate(scenario, make_planner(planner, **options), n_steps=steps)
    metrics, _ = rundir.write(result, out)
    kept = ("collision_pairs", "min_separation_m", "solver_failures", "energy_kj", "tracking_error_m", "complete")
    return {"planner": planner, "n_agents": scenario.n_agents, "steps": metrics["steps"], **_times(result),
            "peak_memory_mb": memory.peak_mb, **{k: metrics[k] for k in kept}, "run_dir": str(out)}, result.positions


def _times(result: Result) -> dict:
    """Per-step wall times (all steps and steps that bargained), iterations, per-agent solve times."""
    step_s = np.array([i.compute_time_s for i in result.infos])
    iterations = np.array([i.iterations for i in result.infos])
    agent_ms = np.concatenate([i.agent_solve_s for i in result.infos]) * 1e3
    bargained = step_s[iterations > 1]
    return {
        "step_median_s": float(np.median(step_s)), "step_p95_s": float(np.percentile(step_s, 95)),
        "step_mean_s": float(step_s.mean()), "total_compute_s": float(step_s.sum()),
        "bargaining_steps": int(len(bargained)),
        "bargaining_step_median_s": float(np.median(bargained)) if len(bargained) else None,
        "iterations_mean": float(iterations.mean()), "iterations_max": int(iterations.max()),
        "agent_solve_median_ms": float(np.median(agent_ms)), "agent_solve_p95_ms": float(np.percentile(agent_ms, 95)),
        "realtime_share": float(np.mean(step_s <= TAU_S)),
    }


def scaling_exponent(rows: list[dict]) -> float | None:
    """Least-squares slope of log(median step time) against log N."""
    if len(rows) < 2:
        return None
    n = np.log([r["n_agents"] for r in rows])
    t = np.log([r["step_median_s"] for r in rows])
    return float(np.polyfit(n, t, 1)[0])


def machine() -> dict:
    """CPU model, cores and library versions of this machine."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {**rundir.versions(), "cpu_model": model}


def cases(settings: BenchSettings) -> list[tuple]:
    """(label, variant, planner, scenario maker, steps, options) of every timed run, in running order."""
    out = []
    for n in sorted(set(settings.agents) | set(settings.central_agents)):
        planners = (["nbs", "decentral"] if n in settings.agents else ["nbs"])
        planners += ["central"] if n in settings.central_agents else []
        out += [("show", "", planner, lambda n=n: scaled_show(n), settings.steps, {}) for planner in planners]
    for n in settings.ray_agents if ray_installed() else ():
        options = {"executor": "ray", "workers": settings.ray_workers}
        out += [("ray", "", planner, lambda n=n: scaled_show(n), settings.steps, options) for planner in ("nbs", "decentral")]
    for n in settings.swap_agents:
        out += [("swap", "", planner, lambda n=n: antipodal_swap(n), settings.swap_steps, {}) for planner in ("nbs", "decentral")]
    if settings.ablation_agents in settings.agents:
        out += [("ablation", variant, "nbs", lambda: scaled_show(settings.ablation_agents), settings.steps, options)
                for variant, options in settings.ablations if _available(options)]
    qp = [p for p in ("qp-dmpc", "qp-dmpc-hard", "bvc") if p in planner_names()]
    for n in settings.qp_agents if qp else ():
        out += [("transition", "", planner, lambda n=n: load(QP_SCENARIO, n_agents=n), None, {}) for planner in qp]
    return out


def ray_installed() -> bool:
    """True when Ray can be imported (the `ray` extra)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _available(options: dict) -> bool:
    """False for a compiled ablation on a machine without a C compiler."""
    return options.get("codegen") != "on" or compiler() is not None


def bench(out: Path, settings: BenchSettings = BenchSettings(), progress=print) -> dict:
    """Run every timing of the module docstring; bench.json, bench.md and the figures are rewritten after
    each run, so an interrupted bench keeps what it finished (and says so)."""
    out = Path(out)
    if not set(settings.ray_agents) <= set(settings.agents):
        raise InputError(f"--ray-agents: expected fleet sizes among --agents ({', '.join(map(str, settings.agents))}), "
                         f"got {', '.join(map(str, settings.ray_agents))}")
    todo = cases(settings)
    scenarios = [make_scenario() for _, _, _, make_scenario, _, _ in todo]  # bad sizes fail before anything runs
    (out / "runs").mkdir(parents=True, exist_ok=True)
    started, load_start = time.strftime("%Y-%m-%d %H:%M:%S %Z"), rundir.load_average()
    rows: list[dict] = []
    flown: dict[tuple[str, int], np.ndarray] = {}  # the local shows' positions, for the Ray runs to compare
    for index, ((label, variant, planner, _, steps, options), scenario) in enumerate(zip(todo, scenarios)):
        progress(f"bench {index + 1}/{len(todo)}: {planner} N={scenario.n_agents} ({label}{' ' + variant if variant else ''})")
        options = {**({} if settings.workers is None else {"workers": settings.workers}), **options}
        row, positions = timed_run(planner, scenario, steps, out / "runs" / f"{label}{index}-{planner}-{scenario.n_agents}",
                                   options)
        key = (planner, scenario.n_agents)
        if label == "show" and scenario.n_agents in settings.ray_agents:
            flown[key] = positions
        elif label == "ray" and key in flown and flown[key].shape == positions.shape:
            row["max_position_difference_m"] = float(np.max(np.abs(positions - flown[key])))
        rows.append({"case": label, "variant": variant, **row})
        complete = row["complete"] and index == len(todo) - 1
        result = _write(out, settings, rows, started + f" ({rundir.load_note(load_start, rundir.load_average())})",
                        complete)
        if not row["complete"]:
            raise KeyboardInterrupt
    return result


def _write(out: Path, settings: BenchSettings, rows: list[dict], started: str, complete: bool) -> dict:
    result = {"started": started, "complete": complete, "machine": machine(), "settings": _settings_dict(settings),
              "rows": rows, "nbs_scaling_exponent": scaling_exponent(_select(rows, "show", "nbs", settings.agents))}
    figures = _figures(rows, settings, out)
    rundir.write_json(out / "bench.json", result)
    rundir.atomic_write_text(out / "bench.md", _markdown(result, settings, figures))
    return result


def _settings_dict(s: BenchSettings) -> dict:
    return {**asdict(s), "bench_scenario": BENCH_SCENARIO, "swap_scenario": SWAP_SCENARIO, "qp_scenario": QP_SCENARIO}


def _select(rows: list[dict], case: str, planner: str, agents=None) -> list[dict]:
    return sorted((r for r in rows if r["case"] == case and r["planner"] == planner
                   and (agents is None or r["n_agents"] in agents)), key=lambda r: r["n_agents"])


def _figures(rows: list[dict], settings: BenchSettings, out: Path) -> dict[str, str]:
    """Step time vs N (log-log) with the real-time line; per-agent solve time vs N."""
    figures = {}
    for key, name, ylabel, line in (("step_median_s", "time_vs_n.png", "wall time per control step (s)", TAU_S),
                                    ("agent_solve_median_ms", "agent_solve_vs_n.png", "local solve per agent and step (ms)", None)):
        fig, ax = plt.subplots(figsize=(6, 4.2))
        for planner in ("nbs", "decentral", "central"):
            sel = _select(rows, "show", planner)
            if sel:
                ax.loglog([r["n_agents"] for r in sel], [r[key] for r in sel], "o-", label=planner)
        if line:
            ax.axhline(line, color="r", ls="--", lw=1, label=f"real time (τ = {line:g} s)")
        ax.set_xlabel("drones N")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figures[key] = name
    return figures


def _f(value, pattern: str = "{:.3f}") -> str:
    return "–" if value is None else pattern.format(value)


def _markdown(result: dict, settings: BenchSettings, figures: dict) -> str:
    m = result["machine"]
    rows = result["rows"]
    lines = [
        "# Benchmark: compute time of the planners",
        "",
        f"- produced by `nbsdmpc bench` (started {result['started']}); every figure below was measured in this one run",
        *([] if result["complete"] else ["- **incomplete: the bench was interrupted or is still running; the rows below "
                                         "are the runs it finished**"]),
        f"- machine: {m['cpu_model']}, {m['cpu_count']} cores, {m['platform']}",
        f"- versions: nbsdmpc {m['nbsdmpc']}, Python {m['python']}, CasADi {m['casadi']} (Ipopt with MUMPS), "
        f"NumPy {m['numpy']}, SciPy {m['scipy']}",
        f"- fleet: `{BENCH_SCENARIO}` scaled to N drones (formation lengths, workspace and the transition's duration "
        f"× N/100, spin ÷ N/100: slots as far apart and drones as fast as at N = 100), first "
        f"{settings.steps} control steps (τ = {TAU_S:g} s), each planner with its default settings "
        f"and worker processes (one per core); safety columns come from the continuous-time checker",
        "- a step's wall time covers the whole fleet: neighbour search, every local solve and, for NBS-DMPC, "
        "all bargaining iterations; 'bargaining steps' are the steps with more than one iteration",
        "",
        "## Time per control step",
        "",
        "| planner | N | median (s) | p95 (s) | steps ≤ τ | bargaining steps | median of those (s) | iterations mean / max "
        "| local solve median / p95 (ms) | collisions | min sep (m) | solver failures | peak memory (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted((r for r in rows if r["case"] == "show"), key=lambda r: (r["planner"], r["n_agents"])):
        lines.append(
            f"| {r['planner']} | {r['n_agents']} | {r['step_median_s']:.3f} | {r['step_p95_s']:.3f} | "
            f"{100 * r['realtime_share']:.0f} % | {r['bargaining_steps']} | {_f(r['bargaining_step_median_s'])} | "
            f"{r['iterations_mean']:.2f} / {r['iterations_max']} | {r['agent_solve_median_ms']:.2f} / "
            f"{r['agent_solve_p95_ms']:.2f} | {r['collision_pairs']} | {_f(r['min_separation_m'], '{:.2f}')} | "
            f"{r['solver_failures']} | {_f(r.get('peak_memory_mb'), '{:.0f}')} |")
    exponent = result["nbs_scaling_exponent"]
    lines += ["", f"NBS-DMPC scaling exponent (slope of log median step time vs log N, N = "
              f"{', '.join(str(n) for n in settings.agents)}): **{_f(exponent, '{:.2f}')}** (goal ≤ 1.1). Peak memory: "
              "the summed proportional set size of the bench process and its workers, sampled every 0.25 s "
              "(`nbsdmpc.studies.memory`; it includes what the bench process kept from earlier runs).", ""]
    lines += _ray_section(rows, settings)
    ratios = []
    for c in _select(rows, "show", "central"):
        nbs = [r for r in _select(rows, "show", "nbs") if r["n_agents"] == c["n_agents"]]
        if nbs:
            ratios.append(f"| {c['n_agents']} | {c['step_median_s']:.3f} | {nbs[0]['step_median_s']:.3f} | "
                          f"{c['step_median_s'] / nbs[0]['step_median_s']:.1f}× |")
    if ratios:
        lines += ["## Centralized MPC against NBS-DMPC at equal N (same run)", "",
                  "| N | centralized median (s) | NBS-DMPC median (s) | ratio |", "|---|---|---|---|", *ratios,
                  "", "Seed 003 reports 12.5 s / 1.2 s ≈ 10× for 50–200 drones.", ""]
    ablations = [r for r in rows if r["case"] == "ablation"]
    if ablations:
        base = [r for r in _select(rows, "show", "nbs") if r["n_agents"] == settings.ablation_agents][0]
        lines += [f"## What each choice buys: NBS-DMPC at N = {settings.ablation_agents} with one setting changed "
                  "(same run)", "",
                  "| variant | step median (s) | vs default | local solve median (ms) | iterations mean | energy (kJ) "
                  "| tracking (m) | collisions |", "|---|---|---|---|---|---|---|---|"]
        for r in [{**base, "variant": "default (GN-SQP, one worker per core)"}, *ablations]:
            lines.append(f"| {r['variant']} | {r['step_median_s']:.3f} | {r['step_median_s'] / base['step_median_s']:.2f}× | "
                         f"{r['agent_solve_median_ms']:.2f} | {r['iterations_mean']:.2f} | {r['energy_kj']:.1f} | "
                         f"{r['tracking_error_m']:.3f} | {r['collision_pairs']} |")
        lines.append("")
    swaps = [r for r in rows if r["case"] == "swap"]
    if swaps:
        lines += ["## Full antipodal swaps: every drone crosses the circle, all meet in the middle", "",
                  f"`{SWAP_SCENARIO}` with N drones on a circle grown so the starts are ≥ 2 d_safe apart, whole swap.", "",
                  "| planner | N | steps | median (s) | p95 (s) | steps ≤ τ | iterations mean / max | local solve median "
                  "/ p95 (ms) | collisions | min sep (m) | solver failures |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sorted(swaps, key=lambda r: (r["planner"], r["n_agents"])):
            lines.append(f"| {r['planner']} | {r['n_agents']} | {r['steps']} | {r['step_median_s']:.3f} | "
                         f"{r['step_p95_s']:.3f} | {100 * r['realtime_share']:.0f} % | {r['iterations_mean']:.2f} / "
                         f"{r['iterations_max']} | {r['agent_solve_median_ms']:.2f} / {r['agent_solve_p95_ms']:.2f} | "
                         f"{r['collision_pairs']} | {_f(r['min_separation_m'], '{:.2f}')} | {r['solver_failures']} |")
        lines.append("")
    transitions = [r for r in rows if r["case"] == "transition"]
    if transitions:
        lines += [f"## QP DMPC planners on full `{QP_SCENARIO}` transitions", "",
                  "| planner | N | per-agent solve median / p95 (ms) | step median (s) | transition compute total (s) "
                  "| collisions | solver failures |", "|---|---|---|---|---|---|---|"]
        for r in sorted(transitions, key=lambda r: (r["planner"], r["n_agents"])):
            lines.append(f"| {r['planner']} | {r['n_agents']} | {r['agent_solve_median_ms']:.2f} / "
                         f"{r['agent_solve_p95_ms']:.2f} | {r['step_median_s']:.3f} | {r['total_compute_s']:.1f} | "
                         f"{r['collision_pairs']} | {r['solver_failures']} |")
        lines += ["", "Published anchors: seed 000 3.94 ms per on-demand QP vs 12.91 ms BVC; seed 004 0.5 s per "
                  "transition; Luis & Schoellig's C++ code 12.4 s single-threaded / 4.2 s on 8 threads for 100 agents.", ""]
    lines += ["## Figures", "", f"![time per step vs N]({figures['step_median_s']})", "",
              f"![local solve time vs N]({figures['agent_solve_median_ms']})", ""]
    return "\n".join(lines)


def _ray_section(rows: list[dict], settings: BenchSettings) -> list[str]:
    """The shows flown again on Ray actors: time per step against the local process pool of the same N, overhead,
    memory, and the largest position difference between the two runs."""
    if not settings.ray_agents:
        return []
    head = [f"## The cluster path: the same shows on {settings.ray_workers} Ray actors (a local Ray)", ""]
    ray_rows = sorted((r for r in rows if r["case"] == "ray"), key=lambda r: (r["planner"], r["n_agents"]))
    if not ray_rows:
        why = "the bench has not flown them yet" if ray_installed() else 'Ray is not installed (`pip install -e ".[ray]"`)'
        return head + [f"Not measured: {why}.", ""]
    lines = head + ["| planner | N | Ray median / p95 (s) | local median (s) | overhead per step (s) | local solve median (ms) "
                    "| collisions | peak memory (MB) | largest position difference to the local run (m) |",
                    "|---|---|---|---|---|---|---|---|---|"]
    for r in ray_rows:
        local = [s for s in _select(rows, "show", r["planner"]) if s["n_agents"] == r["n_agents"]]
        base = local[0]["step_median_s"] if local else None
        lines.append(f"| {r['planner']} | {r['n_agents']} | {r['step_median_s']:.3f} / {r['step_p95_s']:.3f} | {_f(base)} | "
                     f"{_f(None if base is None else r['step_median_s'] - base, '{:+.3f}')} | "
                     f"{r['agent_solve_median_ms']:.2f} | {r['collision_pairs']} | {_f(r.get('peak_memory_mb'), '{:.0f}')} | "
                     f"{_f(r.get('max_position_difference_m'), '{:.1e}')} |")
    return lines + ["", "The local pool solves one rank in the bench process and the others in forked workers; on Ray "
                    "every rank is an actor, and each step ships the problems and solutions through Ray's object store. "
                    "On a cluster: `ray start --head` on one machine, `ray start --address HEAD:6379` on the others, then "
                    "`nbsdmpc run ... --executor ray --address HEAD:6379 --workers W` (docs/performance.md).", ""]


def parse_agents(text: str, option: str) -> tuple[int, ...]:
    """'25,50,100' -> (25, 50, 100); InputError naming the option otherwise."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or min(values) < 2:
        raise InputError(f"{option}: expected comma-separated drone counts >= 2, got {text!r}")
    return values
