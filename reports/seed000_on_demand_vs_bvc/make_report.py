"""Seed 000's on-demand vs BVC table (issue 5) on `seed000_square_obstacles`; writes OUT/report.md.

    python reports/seed000_on_demand_vs_bvc/make_report.py [--out reports/seed000_on_demand_vs_bvc]
                                                         [--planners qp-dmpc,bvc,qp-dmpc-hard,nbs]

Two cases, each planner one run with the scenario's seed, in this process (workers = 1), one after another:
  - scheduled: the built-in scenario as it is (the reference reaches the square at 12 s);
  - point-to-point: seed 000's task, the targets given from t = 0 (the keyframe at 0 s, profile "step"),
    so the mission time is the planner's own transit time;
plus qp-dmpc and bvc point-to-point without the formation term (q_f = 0), to show what it does.
Every run is a run directory under OUT/runs/ checked by the continuous-time checker (`nbsdmpc check`).
About a minute on 2 idle cores (NBS-DMPC takes most of it).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path


import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from nbsdmpc.check import safety
from nbsdmpc.errors import InputError
from nbsdmpc.io import rundir
from nbsdmpc.io.trajectory import read_csv
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import Result, simulate

SCENARIO = "seed000_square_obstacles"
SEED = {  # seed 000, comparison table: proposed on-demand method vs BVC (4 drones, square, obstacles)
    "qp-dmpc": {"length": 21.3, "speed": 0.77, "solve_ms": 3.94, "mission": 27.66},
    "bvc": {"length": 22.0, "speed": 0.72, "solve_ms": 12.91, "mission": 30.65},
}
LABELS = {"qp-dmpc": "on demand (`qp-dmpc`)", "bvc": "BVC (`bvc`)", "qp-dmpc-hard": "hard planes (`qp-dmpc-hard`)",
          "nbs": "NBS-DMPC (`nbs`)"}


ABLATION = "point-to-point, q_f = 0"


def cases() -> dict:
    """The two scenarios: as built in, and point-to-point (targets from t = 0)."""
    sc = scenario.load(SCENARIO)
    p2p = dataclasses.replace(sc, show=(dataclasses.replace(sc.show[0], at=0.0, profile="step"),))
    return {"scheduled": sc, "point-to-point": p2p}


def formation_error(r: Result) -> np.ndarray:
    """(K+1,) seed 000's χ(k) = Σ_i Σ_{j≠i} (||p_j - p_i|| - ||d_ij,ref||)², d_ij,ref from the final square."""
    slots = r.references[-1]
    ref = np.linalg.norm(slots[:, None] - slots[None], axis=2)
    dist = np.linalg.norm(r.positions[:, :, None] - r.positions[:, None], axis=3)
    return ((dist - ref) ** 2).sum(axis=(1, 2))


class RowCounter:
    """The planner, recording how many constraint rows each drone's QP had in every step (QP planners)."""

    def __init__(self, planner):
        self.planner, self.rows = planner, []

    def __getattr__(self, name):
        return getattr(self.planner, name)

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray):
        out = self.planner.step(k, states, u_prev)
        if hasattr(self.planner, "active_rows"):
            self.rows.append(np.array(self.planner.active_rows))
        return out


def obstacle_clearances(run_dir: Path) -> list[float]:
    """The checker's minimum clearance to each obstacle on its own (continuous time, beyond its radius)."""
    spec, _ = safety.read_run_spec(run_dir / "run.json")
    traj = read_csv(run_dir / "trajectory.csv")
    return [safety.check(traj, dataclasses.replace(spec, obstacles=(o,))).min_obstacle_clearance_m
            for o in spec.obstacles]


def run(sc, planner: str, out: Path) -> tuple[dict, Result | None]:
    """One checked run and the seed-000 figures of it (or the planner's one-line refusal)."""
    load_start, start = rundir.load_average(), time.perf_counter()
    try:
        counter = RowCounter(make_planner(planner, workers=1))
        result = simulate(sc, counter, progress=False)
    except InputError as exc:
        return {"planner": planner, "error": str(exc)}, None
    values, report = rundir.write(result, out)
    clearances = obstacle_clearances(out)
    solve_ms = np.concatenate([i.agent_solve_s for i in result.infos]) * 1e3
    straight = np.linalg.norm(result.references[-1] - result.positions[0], axis=1)
    mission = values["mission_time_s"]
    chi = formation_error(result)
    row = {
        "planner": planner, "length_m": values["path_length_m"],
        "length_total_m": float(values["path_length_m"] * sc.n_agents), "straight_m": float(straight.mean()),
        "speed_m_s": values["path_length_m"] / mission if mission else None, "mission_s": mission,
        "solve_median_ms": float(np.median(solve_ms)), "solve_mean_ms": float(solve_ms.mean()),
        "solve_p95_ms": float(np.percentile(solve_ms, 95)), "min_separation_m": values["min_separation_m"],
        "min_obstacle_clearance_m": values["min_obstacle_clearance_m"], "collision_pairs": values["collision_pairs"],
        "safety_violations": values["safety_violations"], "success": values["success"],
        "solver_failures": values["solver_failures"], "failed_local_solves": values["failed_local_solves"],
        "formation_error_mean": float(chi.mean()), "formation_error_end": float(chi[-1]),
        "rows_mean": float(np.mean(counter.rows)) if counter.rows else None,
        "moving_obstacle_clearance_m": next((c for c, o in zip(clearances, sc.obstacles) if o.path is not None), None),
        "obstacle_clearances_m": clearances,
        "wall_s": time.perf_counter() - start, "load": rundir.load_note(load_start, rundir.load_average()),
        "violations": [v.describe() for v in report.violations[:3]],
    }
    print(f"{out.name}: length {row['length_m']:.2f} m, mission {mission} s, solve {row['solve_median_ms']:.2f} ms, "
          f"ok {report.ok}, {row['wall_s']:.0f} s", flush=True)
    return row, result


def _f(value, pattern: str) -> str:
    return "–" if value is None else pattern.format(value)


def table(rows: list[dict], planners: list[str], with_seed: bool) -> list[str]:
    """The seed-000 table, one column per planner ("ours / seed" where the seed has a number)."""
    by = {r["planner"]: r for r in rows}
    lines = ["| metric | " + " | ".join(LABELS.get(p, p) for p in planners) + " |", "|---|" + "---|" * len(planners)]
    metrics = [("length_m", "length", "trajectory length, mean per drone (m)", "{:.2f}"),
               ("speed_m_s", "speed", "average speed = length / mission time (m/s)", "{:.2f}"),
               ("solve_mean_ms", "solve_ms", "solve time per drone per step, mean (ms)", "{:.2f}"),
               ("solve_median_ms", None, "solve time per drone per step, median (ms)", "{:.2f}"),
               ("mission_s", "mission", "mission time (s)", "{:.2f}"),
               ("length_total_m", None, "trajectory length, fleet total (m)", "{:.1f}"),
               ("straight_m", None, "straight line start → slot, mean per drone (m)", "{:.2f}"),
               ("min_separation_m", None, "min separation, checker (m; d_safe 0.4, seed r_min 0.2)", "{:.3f}"),
               ("min_obstacle_clearance_m", None, "min obstacle clearance beyond r_obs, checker (m)", "{:.3f}"),
               ("collision_pairs", None, "colliding pairs / checker violations", "{}"),
               ("moving_obstacle_clearance_m", None, "min clearance to the moving obstacle, checker (m)", "{:.3f}"),
               ("rows_mean", None, "constraint rows (collision + obstacle) per drone per step, mean", "{:.2f}"),
               ("formation_error_mean", None, "formation error χ against the square, mean over the run (m²)",
                "{:.2f}"),
               ("success", None, "success (checker ok, all arrived, no failed solve)", "{}")]
    for key, seed_key, label, pattern in metrics:
        cells = []
        for p in planners:
            r = by[p]
            if "error" in r:
                cells.append("refused" if key == "length_m" else "")
                continue
            cell = _f(r[key], pattern)
            if key == "collision_pairs":
                cell = f"{r['collision_pairs']} / {r['safety_violations']}"
            if with_seed and seed_key and p in SEED:
                cell += f" / **{SEED[p][seed_key]:g}**"
            cells.append(cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    refusals = [f"- {LABELS.get(r['planner'], r['planner'])} refused: {r['error']}" for r in rows if "error" in r]
    return lines + ([""] + refusals if refusals else [])


def top_views(results: dict[str, Result], sc, path: Path) -> None:
    """Top view per planner with the poles, the sphere and the moving obstacle's path (radii incl. r_obs)."""
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.4), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items()):
        for i in range(r.positions.shape[1]):
            ax.plot(r.positions[:, i, 0], r.positions[:, i, 1], lw=0.9)
        ax.plot(r.positions[0, :, 0], r.positions[0, :, 1], "o", ms=3, color="k")
        ax.plot(r.references[-1, :, 0], r.references[-1, :, 1], "x", ms=5, color="r")
        for o in sc.obstacles:
            if o.path is not None:
                ax.plot(o.path[:, 1], o.path[:, 2], "--", color="gray", lw=0.8)
                ax.add_patch(plt.Circle(tuple(o.at(r.t[-1])[0, :2]), o.radius, color="gray", alpha=0.3))
            else:
                ax.add_patch(plt.Circle(tuple(o.center[:2]), o.radius, color="tab:brown", alpha=0.4))
        ax.set_title(LABELS.get(name, name).replace("`", ""), fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(-4, 4)
        ax.set_ylim(-4, 4)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def chi_plot(results: dict[str, Result], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for name, r in results.items():
        ax.plot(r.t, formation_error(r), label=LABELS.get(name, name).replace("`", ""), lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("χ (m²)")
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--planners", default="qp-dmpc,bvc,qp-dmpc-hard,nbs")
    args = ap.parse_args()
    planners = args.planners.split(",")
    started, load0 = time.strftime("%Y-%m-%d %H:%M:%S %Z"), rundir.load_average()
    rows, figures = {}, {}
    for case, sc in cases().items():
        rows[case], results = [], {}
        for p in planners:
            row, result = run(sc, p, args.out / "runs" / f"{case}-{p}")
            rows[case].append(row)
            if result is not None:
                results[p] = result
        slug = case.replace("-", "_")
        top_views(results, sc, args.out / f"top_{slug}.png")
        chi_plot(results, args.out / f"formation_error_{slug}.png")
        figures[case] = (f"top_{slug}.png", f"formation_error_{slug}.png")
    bare = dataclasses.replace(cases()["point-to-point"], q_formation=0.0)
    rows[ABLATION] = [run(bare, p, args.out / "runs" / f"point-to-point-qf0-{p}")[0]
                      for p in planners if p in ("qp-dmpc", "bvc")]
    note = rundir.load_note(load0, rundir.load_average())
    rundir.write_json(args.out / "results.json", {"started": started, "load": note, "cases": rows})
    rundir.atomic_write_text(args.out / "report.md", markdown(rows, planners, figures, started, note))
    print(f"wrote {args.out / 'report.md'}")


def markdown(rows: dict, planners: list[str], figures: dict, started: str, note: str) -> str:
    info = rundir.versions()
    sc = cases()["scheduled"]
    lines = [
        "# Seed 000: on-demand collision constraints vs Buffered Voronoi Cells",
        "",
        "Regenerate: `python reports/seed000_on_demand_vs_bvc/make_report.py` (about a minute).",
        "",
        "## What was run",
        "",
        f"- scenario `{SCENARIO}`: {sc.description}; N = {sc.n_agents}, dt = {sc.dt:g} s, K = {sc.horizon}, "
        f"d_safe = {sc.d_safe:g} m, limits {dict(sc.limits)}, formation keeping q_f = {sc.q_formation:g}, "
        f"seed {sc.seed}; obstacle radii hold seed 000's r_obs = 0.2 m (the checker's clearance is measured "
        "beyond it)",
        "- **scheduled**: the scenario as built in (the reference reaches the square at 12 s, so no mission time "
        "can be shorter); **point-to-point**: seed 000's task, the targets given from t = 0",
        "- planners (one run each, in this process, one after another): " + ", ".join(f"`{p}`" for p in planners),
        f"- started {started}; machine {info['platform']}, {info['cpu_count']} cores; "
        f"{note}; per run the load is in `results.json`",
        f"- versions: CasADi {info['casadi']} (QPs: DAQP through `casadi.conic`; NBS-DMPC: its default local solver, GN-SQP with DAQP), "
        f"NumPy {info['numpy']}, Python {info['python']}",
        "- separation, obstacle clearance, collisions and success come from the continuous-time checker "
        "(`nbsdmpc check runs/<case>-<planner>`)",
        "",
    ]
    for case, with_seed in (("point-to-point", True), ("scheduled", False)):
        lines += [f"## {case}", ""]
        if with_seed:
            lines += ["Ours / **seed 000** where the seed has a number (its table has on-demand and BVC only).", ""]
        lines += table(rows[case], planners, with_seed) + [""]
        top, chi = figures[case]
        lines += [f"![top view]({top})", "", "Top view (o start, x slot; brown: poles and the sphere, radius incl. "
                  "r_obs; gray: the moving obstacle's path and its final position).", "",
                  f"![formation error]({chi})", "", "Seed 000's formation error χ(t) against the final square.", ""]
    lines += ["## Formation term", "", "qp-dmpc and bvc point-to-point with and without seed 000's formation term "
              f"(q_f = {sc.q_formation:g} against q_f = 0); χ is measured against the final square, so it also counts "
              "the transit from the start line.", "", "| planner | χ mean, q_f on / off (m²) | length on / off (m) | "
              "mission time on / off (s) |", "|---|---|---|---|"]
    on = {r["planner"]: r for r in rows["point-to-point"] if "error" not in r}
    for r in rows[ABLATION]:
        if "error" in r or r["planner"] not in on:
            continue
        a = on[r["planner"]]
        lines.append(f"| {LABELS[r['planner']]} | {a['formation_error_mean']:.2f} / {r['formation_error_mean']:.2f} | "
                     f"{a['length_m']:.2f} / {r['length_m']:.2f} | {_f(a['mission_s'], '{:.1f}')} / "
                     f"{_f(r['mission_s'], '{:.1f}')} |")
    lines += ["", "## Reading", ""] + reading(rows, planners) + [""]
    lines += ["## Where ours differ from seed 000, and why", ""] + differences(rows) + [""]
    return "\n".join(lines) + "\n"


def ratios(row_a: dict, row_b: dict) -> dict:
    """BVC / on-demand ratios of the four seed metrics (None where a value is missing)."""
    keys = {"length": "length_m", "speed": "speed_m_s", "solve_ms": "solve_mean_ms", "solve_median": "solve_median_ms",
            "mission": "mission_s"}
    return {k: (row_b[v] / row_a[v] if row_a.get(v) and row_b.get(v) else None) for k, v in keys.items()}


def differences(rows: dict) -> list[str]:
    """Why our numbers differ from the seed's, with the measured ratios."""
    by = {r["planner"]: r for r in rows["point-to-point"] if "error" not in r}
    lines = []
    if "qp-dmpc" in by and "bvc" in by:
        ours = ratios(by["qp-dmpc"], by["bvc"])
        seed = {k: SEED["bvc"][k] / SEED["qp-dmpc"][k] for k in SEED["bvc"]}
        keys = ("length", "speed", "solve_ms", "solve_median", "mission")
        lines += ["BVC / on demand, point-to-point, ours against the seed's (the seed gives a mean solve time, "
                  "\"average solving time\"):", "",
                  "| ratio | length | speed | solve time, mean | solve time, median | mission time |",
                  "|---|---|---|---|---|---|",
                  "| ours | " + " | ".join(_f(ours[k], "{:.2f}") for k in keys) + " |",
                  "| seed 000 | " + " | ".join(f"{seed[k]:.2f}" if k in seed else "–" for k in keys) + " |", ""]
    straight = by["qp-dmpc"]["straight_m"] if "qp-dmpc" in by else float("nan")
    lines += [
        f"- **Scale.** Seed 000 does not publish its map (starts, targets, obstacle sizes and paths). Ours is the "
        f"built-in scenario: {straight:.2f} m from start to slot per drone in a straight line, against the seed's "
        "21–22 m flown, so our lengths and mission times are several times shorter; the ratios above are what "
        "can be compared.",
        "- **Mission time.** Ours is the first time from which every drone stays within the goal tolerance (0.1 m) "
        "of its slot (and not before the reference arrives); the seed's is the time until all reached their "
        "targets. In the scheduled case the reference only arrives at 12 s, so no planner can be faster; the "
        "point-to-point case gives the targets from t = 0, as the seed does.",
        "- **Average speed.** The seed's numbers satisfy speed = length / mission time (21.3 / 27.66 = 0.77, "
        "22.0 / 30.65 = 0.72), so we compute it the same way.",
        "- **Solve times.** Our QP has 45 inputs (K = 15 steps × 3 accelerations) and is solved by DAQP (dual "
        "active set, C) through `casadi.conic`, in one process, on a shared 2-core machine (load above); the seed "
        "optimizes B-spline control points with a solver and language it does not name, \"on a standard desktop "
        "CPU\". Absolute times are therefore not comparable. The ratio is: BVC imposes every neighbour's and every "
        "obstacle's plane at all K steps (K × (3 + 5) = 120 rows), the on-demand QP only the rows of predicted "
        "conflicts (the mean per drone and step is in the table); our on-demand QP keeps a fixed layout of up to "
        "3 + 5 rows with unused rows unbounded, so it is not smaller in size, only in active rows.",
        "- **Separation.** The scenario asks for d_safe = 0.4 m between drones (its author took the seed's "
        "flight margin; seed 000's simulation uses r_min = 0.2 m), which is stricter; the minima above are "
        "checked against 0.4 m. Obstacle radii hold r_obs = 0.2 m, so a clearance >= 0 means >= r_obs.",
        "- **Where the on-demand row goes.** One tangent-plane row per obstacle the previous plan enters, at the "
        "first predicted violation step k_c (as our neighbour rows, after Luis & Schoellig); seed 000 puts "
        "neighbour rows at k_c − 1 and says only \"linearized and added on-demand\" for obstacles. The planning "
        "radius is the obstacle's radius plus margin × d_safe (0.08 m) for the chord between samples.",
        "- **Formation keeping.** Both QP planners have seed 000's term with the scenario's q_f = 0.5, next to "
        "this QP's terminal weight q = 1000 (the seed gives no weights); the table above shows what it changes "
        "here. NBS-DMPC has the same term in its NLP.",
        "- **One run.** One seed, one run per planner; the seed does not say how many runs its table averages.",
    ]
    return lines


def reading(rows: dict, planners: list[str]) -> list[str]:
    """Sentences computed from the measured numbers."""
    out = []
    for case in ("point-to-point", "scheduled"):
        by = {r["planner"]: r for r in rows[case] if "error" not in r}
        if "qp-dmpc" in by and "bvc" in by:
            a, b = by["qp-dmpc"], by["bvc"]
            out.append(f"- {case}: on demand flew {a['length_m']:.2f} m per drone against BVC's {b['length_m']:.2f} m "
                       f"(seed: 21.3 vs 22.0 m), mission time {_f(a['mission_s'], '{:.1f}')} vs "
                       f"{_f(b['mission_s'], '{:.1f}')} s (seed 27.66 vs 30.65 s); its QPs took "
                       f"{b['solve_mean_ms'] / a['solve_mean_ms']:.1f}× less time per drone per step on average "
                       f"(median {b['solve_median_ms'] / a['solve_median_ms']:.1f}×; seed 12.91 / 3.94 = 3.3×).")
        unsafe = [p for p, r in by.items() if r["safety_violations"]]
        out.append(f"- {case}: checker violations: " + (", ".join(unsafe) if unsafe else "none") + "; success: "
                   + ", ".join(f"{p} {'yes' if r['success'] else 'no'}" for p, r in by.items()) + ".")
    return out


if __name__ == "__main__":
    main()
