"""`nbsdmpc compare`: run several planners on one scenario with one seed and write a report.

Planners run one after another, each with its own worker processes, so that their compute times are
measured on the same, otherwise idle machine. Every planner's run directory is kept under runs/ and
can be re-checked with `nbsdmpc check`. A planner that cannot handle the scenario (bad settings or an
unsupported feature) gets a row saying so instead of stopping the comparison.
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

from nbsdmpc.errors import InputError
from nbsdmpc.io import rundir
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem.scenario import Scenario, shown
from nbsdmpc.sim.checkpoint import Checkpointing, tidy
from nbsdmpc.sim.closed_loop import Result, simulate
from nbsdmpc.viz import plots

SEED_TABLE_1 = {  # seed 003, Table 1: 50-200 unicycle drones, 500 m x 500 m, averages of 10 runs
    "central": {"energy_kj": 125.3, "tracking_error_m": 0.15, "collision_rate_pct": 0.0,
                "compute_time_per_step_s": 12.5},
    "decentral": {"energy_kj": 142.8, "tracking_error_m": 0.32, "collision_rate_pct": 2.1,
                  "compute_time_per_step_s": 0.3},
    "nbs": {"energy_kj": 128.6, "tracking_error_m": 0.18, "collision_rate_pct": 0.0,
            "compute_time_per_step_s": 1.2},
}
SEED_004_TIMES = {"scp": 12.5, "dec-scp": 3.2, "qp-dmpc": 0.5}  # seed 004: computation time per transition (s)
LABELS = {"nbs": "NBS-DMPC", "central": "Centralized MPC", "decentral": "Decentralized MPC"}
TABLE_COLUMNS = [  # (metrics key, header, format)
    ("energy_kj", "Total energy (kJ)", "{:.4g}"),
    ("tracking_error_m", "Tracking error (m)", "{:.3f}"),
    ("collision_rate_pct", "Collision rate (%)", "{:.1f}"),
    ("compute_time_per_step_s", "Compute time per step (s)", "{:.3f}"),
    ("compute_time_total_s", "Compute time, whole run (s)", "{:.1f}"),
    ("compute_time_per_agent_ms", "Local solve per drone (ms)", "{:.2f}"),
    ("control_effort_mean", "Control effort Σ‖u‖²_R dt per drone", "{:.2f}"),
    ("min_separation_m", "Min separation (m)", "{:.2f}"),
    ("path_length_m", "Path length per drone (m)", "{:.1f}"),
    ("mission_time_s", "Mission time (s)", "{:.1f}"),
    ("success", "Success", "{}"),
    ("solver_failures", "Solver failures", "{}"),
    ("bargaining_iterations_mean", "Bargaining iterations (mean)", "{:.2f}"),
]


def compare(scenario: Scenario, planners: list[str], out: Path, workers: int | None = None,
            animate: bool = False, options: dict | None = None, checkpoint_every_s: float = 300.0) -> dict:
    """Run the planners, write runs/, metrics.json, metrics.csv, figures and report.md into `out`
    (with `animate`, also show_<planner>.gif of every run; `options` go to every planner, e.g. executor).
    Each run keeps a checkpoint in out/checkpoints/ every `checkpoint_every_s` seconds (0: none), which the
    same comparison started again resumes (sim/checkpoint.py)."""
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    rows, results = {}, {}
    options = {**({} if workers is None else {"workers": workers}), **(options or {})}
    started, load_start = time.strftime("%Y-%m-%d %H:%M:%S %Z"), rundir.load_average()
    for name in planners:
        try:
            keep = Checkpointing(out / "checkpoints" / f"{name}.pkl", checkpoint_every_s) if checkpoint_every_s > 0 else None
            result = simulate(scenario, make_planner(name, **options), checkpoint=keep)
        except InputError as exc:
            rows[name] = {"planner": name, "error": str(exc)}
            continue
        values, _ = rundir.write(result, out / "runs" / name)
        rows[name] = {"planner": name, **values}
        results[name] = result
    tidy(out / "checkpoints")
    rundir.write_json(out / "metrics.json", list(rows.values()))
    rundir.atomic_write_text(out / "metrics.csv", _csv(list(rows.values())))
    figures = _figures(results, scenario, out)
    started += f" ({rundir.load_note(load_start, rundir.load_average())})"
    animations = _animations(list(results), out) if animate else {}
    text = _markdown(scenario, planners, rows, figures, started, animations)
    rundir.atomic_write_text(out / "report.md", text)
    return rows


def _csv(rows: list[dict]) -> str:
    keys = ["planner"] + sorted({k for r in rows for k in r} - {"planner"})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _figures(results: dict[str, Result], scenario: Scenario, out: Path) -> dict[str, str]:
    if not results:
        return {}
    made = {
        "trajectories": plots.trajectories(results, out / "trajectories.png"),
        "separation": plots.separation(results, scenario.d_safe, out / "separation.png"),
        "tracking": plots.tracking(results, out / "tracking.png"),
        "energy": plots.energy(results, out / "energy.png"),
        "iterations": plots.iterations(results, out / "iterations.png"),
    }
    return {k: v.name for k, v in made.items() if v is not None}


def _animations(planners: list[str], out: Path) -> dict[str, str]:
    """show_<planner>.gif of every finished run (nbsdmpc.viz.animate), by planner."""
    from nbsdmpc.viz.animate import animate

    return {name: animate(out / "runs" / name, out / f"show_{name}.gif").path.name for name in planners}


def _fmt(value, pattern: str) -> str:
    if value is None:
        return "–"
    return pattern.format(value)


def _markdown(s: Scenario, planners: list[str], rows: dict, figures: dict, started: str,
              animations: dict[str, str] | None = None) -> str:
    info = rundir.versions()
    lines = [
        f"# Comparison: {s.name}",
        "",
        f"{s.description}",
        "",
        "## What was run",
        "",
        f"- scenario `{s.name}` ({shown(s.source)}), model `{s.model_name}`, N = {s.n_agents} drones, seed {s.seed}",
        f"- dt = {s.dt:g} s, horizon H = {s.horizon}, duration {s.duration:g} s, d_safe = {s.d_safe:g} m, "
        f"downwash c = {s.downwash:g}, limits {dict(s.limits)}, cost q = {s.q:g}, R = diag{tuple(s.r)}",
        f"- planners, run one after another on the same machine: {', '.join(planners)}",
        "- planner settings: " + "; ".join(f"`{p}` {s.planner_settings(p) or 'defaults'}" for p in planners),
        f"- machine: {info['platform']}, {info['processor']}, {info['cpu_count']} cores; started {started}",
        f"- versions: nbsdmpc {info['nbsdmpc']}, Python {info['python']}, CasADi {info['casadi']}, "
        f"NumPy {info['numpy']}, SciPy {info['scipy']}",
        "- collision rate, min separation and success come from the continuous-time checker "
        "(`nbsdmpc check runs/<planner>`), not from the planners",
        "- energy follows the multirotor power model of the README (hover power dominates it, so planners differ "
        "by little); the control effort column shows the differences in manoeuvring",
        "",
        "## Results (seed 003 Table 1, extended)",
        "",
        "| Algorithm | " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |",
        "|---|" + "---|" * len(TABLE_COLUMNS),
    ]
    for name in planners:
        row = rows[name]
        label = LABELS.get(name, name)
        if "error" in row:
            lines.append(f"| {label} | not applicable: {row['error']} |" + " |" * (len(TABLE_COLUMNS) - 1))
            continue
        cells = [_fmt(row.get(key), pattern) for key, _, pattern in TABLE_COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += _beside_seeds(s, planners, rows)
    lines += ["", "## Reading", ""] + _reading(s, rows) + [""]
    if figures:
        lines += ["## Figures", ""]
        captions = {
            "trajectories": "Top view of every drone's path (o start, x final slot).",
            "separation": "Smallest distance between any two drones at each sample (ellipsoidal); "
                          "the dashed line is d_safe. The table's minimum is the continuous-time one.",
            "tracking": "Distance to the reference slot: mean (solid) and worst drone (dotted).",
            "energy": "Energy per drone, sorted, from the power model of the README.",
            "iterations": "Bargaining iterations per control step.",
        }
        for key, file in figures.items():
            lines += [f"![{key}]({file})", "", captions[key], ""]
    if animations:
        lines += ["## Animations", "", "Top view and 3-D view of the show; orange drones are closer than 1.5 d_safe "
                  "to another at that sample, red closer than d_safe (`nbsdmpc animate runs/<planner>`).", ""]
        lines += [f"- {LABELS.get(name, name)}: [{file}]({file})" for name, file in animations.items()] + [""]
    return "\n".join(lines) + "\n"


def _beside_seeds(s: Scenario, planners: list[str], rows: dict) -> list[str]:
    """Seed 003's Table 1 beside a unicycle show, seed 004's computation times beside a transition."""
    ok = [n for n in planners if "error" not in rows[n]]
    if s.model_name == "unicycle":
        lines = ["", "### Beside seed 003's published figures", "",
                 "Seed 003 reports averages of 10 runs of its own set-up (50–200 unicycle drones); ours are one "
                 "run of this scenario with one seed.", "",
                 "| Algorithm | Energy (kJ) ours / seed | Tracking (m) ours / seed | Collisions (%) ours / seed "
                 "| Time per step (s) ours / seed |", "|---|---|---|---|---|"]
        keys = ("energy_kj", "tracking_error_m", "collision_rate_pct", "compute_time_per_step_s")
        patterns = {k: p for k, _, p in TABLE_COLUMNS}
        for name in (n for n in ok if n in SEED_TABLE_1):
            cells = [f"{_fmt(rows[name].get(k), patterns[k])} / {SEED_TABLE_1[name][k]:g}" for k in keys]
            lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
        return lines
    timed = [n for n in ok if n in SEED_004_TIMES]
    if not timed:
        return []
    lines = ["", "### Beside seed 004's computation times", "",
             "Seed 004 reports the computation time of a whole transition (its N is not stated); ours is the "
             "planner's wall time summed over this run's steps, one run with one seed.", "",
             "| Algorithm | Computation time (s) ours / seed |", "|---|---|"]
    lines += [f"| {n} | {rows[n]['compute_time_total_s']:.2f} / {SEED_004_TIMES[n]:g} |" for n in timed]
    return lines


def _reading(s: Scenario, rows: dict) -> list[str]:
    """A few plain sentences computed from the measured numbers."""
    ok = {n: r for n, r in rows.items() if "error" not in r}
    text = []
    unsafe = [n for n, r in ok.items() if r["collision_rate_pct"] > 0]
    safe = [n for n in ok if n not in unsafe]
    if safe:
        text.append(f"- Safe by the checker: {', '.join(LABELS.get(n, n) for n in safe)}.")
    for n in unsafe:
        r = ok[n]
        text.append(f"- {LABELS.get(n, n)} collided: {r['collision_rate_pct']:.1f} % of the drones came closer "
                    f"than d_safe = {s.d_safe:g} m (closest {r['min_separation_m']:.2f} m).")
    for n, r in ok.items():
        if not r.get("complete", True):
            text.append(f"- {LABELS.get(n, n)} was stopped after {r['steps']} of {s.n_steps} control steps: its "
                        "numbers cover only the part it flew.")
    failed = [n for n, r in ok.items() if not r["success"]]
    for n in failed:
        r = ok[n]
        why = ("collisions or limit violations" if r["safety_violations"] else
               "stopped before the end" if not r.get("complete", True) else "drones did not all arrive")
        text.append(f"- {LABELS.get(n, n)} did not succeed ({why}; final worst tracking error "
                    f"{r['final_tracking_error_max_m']:.2f} m, goal tolerance {s.goal_tolerance:g} m).")
    for n, r in ok.items():
        if r["solver_failures"]:
            drone_steps = r["steps"] * r["n_agents"]
            text.append(f"- {LABELS.get(n, n)} had {r['solver_failures']} solver failures in {drone_steps} drone-steps "
                        f"({100 * r['solver_failures'] / max(drone_steps, 1):.2f} %): there the drone flew its documented "
                        "fallback, its previous plan shifted by one step (docs/planners.md, Fallback), judged by the "
                        "checker with the rest of the run.")

    def caveat(*names: str) -> str:
        lost = [LABELS.get(n, n) for n in names if not ok[n]["success"]]
        return f" — but {' and '.join(lost)} did not succeed, so this comparison says little" if lost else ""

    if "central" in ok and "nbs" in ok:
        c, b = ok["central"], ok["nbs"]
        de = 100 * (b["energy_kj"] - c["energy_kj"]) / c["energy_kj"]
        text.append(f"- NBS-DMPC used {abs(de):.2f} % {'more' if de >= 0 else 'less'} energy than centralized MPC "
                    f"(seed 003: +2.6 %) and tracked with {b['tracking_error_m']:.3f} m against "
                    f"{c['tracking_error_m']:.3f} m (seed 003: 0.18 vs 0.15 m){caveat('central', 'nbs')}.")
        ratio = c["compute_time_per_step_s"] / max(b["compute_time_per_step_s"], 1e-12)
        text.append(f"- Centralized MPC took {ratio:.2f}× the compute time per step of NBS-DMPC, measured in this "
                    f"run (seed 003: 12.5 s / 1.2 s ≈ 10×).")
    if "decentral" in ok and "nbs" in ok:
        d, b = ok["decentral"], ok["nbs"]
        text.append(f"- Against decentralized MPC, NBS-DMPC changed energy by "
                    f"{100 * (b['energy_kj'] - d['energy_kj']) / d['energy_kj']:+.2f} %, tracking error by "
                    f"{b['tracking_error_m'] - d['tracking_error_m']:+.3f} m and compute time per step by "
                    f"{b['compute_time_per_step_s'] / max(d['compute_time_per_step_s'], 1e-12):.1f}×"
                    f"{caveat('decentral', 'nbs')}.")
    if "qp-dmpc" in ok and "nbs" in ok:
        q, b = ok["qp-dmpc"], ok["nbs"]
        text.append(f"- Against the QP DMPC, NBS-DMPC flew {b['path_length_m']:.2f} m per drone against "
                    f"{q['path_length_m']:.2f} m, used {100 * (b['energy_kj'] - q['energy_kj']) / q['energy_kj']:+.2f} % "
                    f"energy, arrived at {_fmt(b['mission_time_s'], '{:.1f}')} s against "
                    f"{_fmt(q['mission_time_s'], '{:.1f}')} s and needed "
                    f"{b['compute_time_total_s'] / max(q['compute_time_total_s'], 1e-12):.1f}× its compute time"
                    f"{caveat('qp-dmpc', 'nbs')}.")
    for n, r in ok.items():
        real_time = r["compute_time_per_step_s"] <= s.dt
        text.append(f"- {LABELS.get(n, n)}: {r['compute_time_per_step_s']:.3f} s per control step of "
                    f"{s.dt:g} s: {'faster' if real_time else 'slower'} than real time on this machine.")
    return text
