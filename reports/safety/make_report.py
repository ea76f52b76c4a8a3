"""Safety of the hard collision constraints (issue 16): every case judged by the continuous-time checker.

    python reports/safety/make_report.py [--only PREFIX] [--processes 2] [--report-only]

Runs each case once (resumable: a case whose runs/<case>/metrics.json exists is read, not re-run),
two at a time in separate processes (each run serial: Ipopt must not share a process between threads),
and writes results.csv and report.md here. Cases: every built-in scenario with nbs and decentral at its
default size, and with central where N <= 20; antipodal_circle at N = 20 with both local solvers and right_hand_bias 0 / 0.1, with 5 cm
jitter on the starts (10 seeds), with 30 % packet loss, and at N = 50 / 100 (radius grown so the starts
are >= 2 d_safe apart); crossing flows and a head-on line swap of 16 unicycles; 40 double integrators
swapping random points in a fixed 4 x 4 x 2 m box; the penalty-only ablation beside the hard default.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import re
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RUNS = HERE / "runs"
CENTRAL_MAX = 20  # the centralized MPC takes minutes per step beyond (bench: N = 25, 200 steps > 15 min)
KEYS = ("success", "collision_pairs", "min_separation_m", "mission_time_s", "deadlocked_drones",
        "solver_failures", "failed_local_solves", "infeasible_steps", "slack_max_m", "unsafe_plans_rejected",
        "compute_time_per_step_s", "compute_time_per_step_p95_s", "energy_kj", "path_length_m")


def builtin(name: str) -> dict:
    from nbsdmpc.scenario import resolve
    return tomllib.loads(resolve(name).read_text())


def antipodal(n: int, jitter: float = 0.0, seed: int = 0, comm_loss: float = 0.0) -> dict:
    """antipodal_circle with N drones on a circle >= 2 d_safe apart (radius grown), optional start jitter."""
    raw = builtin("antipodal_circle")
    radius = max(50.0, n * 2 * raw["safety"]["d_safe"] / (2 * np.pi) * 1.05)
    raw["agents"] = {"count": n, "start": {"pattern": "circle", "radius": radius, "altitude": 100.0}}
    raw["show"][0]["formation"]["radius"] = radius
    raw["workspace"] = {"min": [-radius - 60, -radius - 60, 0.0], "max": [radius + 60, radius + 60, 200.0]}
    raw["show"][0]["at"] = max(20.0, 2 * radius / 8.0 + 5)
    raw["duration"] = raw["show"][0]["at"] + 20.0
    if jitter > 0:
        rng = np.random.default_rng(seed)
        angles = 2 * np.pi * np.arange(n) / n
        points = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, 100.0)])
        points[:, :2] += rng.normal(0.0, jitter, (n, 2))
        raw["agents"]["start"] = {"pattern": "points", "positions": points.tolist()}
    if comm_loss > 0:
        raw["faults"] = {"comm_loss": comm_loss}
    raw["seed"] = seed
    return raw


def lines_swap(n: int = 16, crossing: bool = False) -> dict:
    """Two lines of n/2 unicycles fly head-on through each other (or cross at right angles)."""
    raw = builtin("antipodal_circle")
    half, spacing = n // 2, 12.0
    offsets = (np.arange(half) - (half - 1) / 2) * spacing
    a = [[-60.0, y, 100.0] for y in offsets]
    b = [[60.0, y, 100.0] for y in offsets] if not crossing else [[x, -60.0, 100.0] for x in offsets]
    a_to = [[60.0, y, 100.0] for y in offsets]
    b_to = [[-60.0, y, 100.0] for y in offsets] if not crossing else [[x, 60.0, 100.0] for x in offsets]
    raw.update(description=f"{n} unicycles, two lines {'crossing' if crossing else 'head-on'}", duration=40.0)
    raw["agents"] = {"count": n, "start": {"pattern": "points", "positions": a + b}}
    raw["show"] = [{"at": 20.0, "formation": {"pattern": "points", "positions": a_to + b_to}}]
    return raw


def box_swap(n: int = 40, seed: int = 0) -> dict:
    """n double integrators swap random points >= 0.5 m apart in a fixed 4 x 4 x 2 m box (d_safe 0.35, c = 2)."""
    raw = builtin("random_transition")
    raw.update(duration=30.0, seed=seed, description=f"{n} double integrators swap random points in a 4x4x2 m box")
    raw["workspace"] = {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 2.0]}
    spec = {"pattern": "random", "separation": 0.5, "downwash": 2.0, "min": [-1.8, -1.8, 0.2], "max": [1.8, 1.8, 1.8]}
    raw["agents"] = {"count": n, "start": dict(spec)}
    raw["show"] = [{"at": 10.0, "formation": dict(spec)}]
    raw.pop("planner", None)
    return raw


def cases() -> list[tuple[str, object, str, dict]]:
    """(case, scenario name or raw table, planner, planner overrides), in running order (quick first)."""
    from nbsdmpc.scenario import builtin_names, load
    out = []
    for name in builtin_names():
        for planner in ("nbs", "decentral"):
            out.append((f"builtin-{name}-{planner}", name, planner, {}))
    for name in builtin_names():  # one NLP over all drones: the built-ins of at most CENTRAL_MAX drones
        if load(name).n_agents <= CENTRAL_MAX:
            out.append((f"builtin-{name}-central", name, "central", {}))
    for solver in ("gn-sqp", "ipopt"):
        for bias in (0.0, 0.1):
            out.append((f"antipodal20-{solver}-bias{bias:g}", "antipodal_circle", "nbs",
                        {"solver": solver, "right_hand_bias": bias}))
    for planner in ("nbs", "decentral"):
        out.append((f"antipodal20-penalty-{planner}", "antipodal_circle", planner, {"collision": "penalty"}))
        out.append((f"antipodal20-loss30-{planner}", antipodal(20, comm_loss=0.3), planner, {}))
        out.append((f"lines16-headon-{planner}", lines_swap(16), planner, {}))
        out.append((f"lines16-crossing-{planner}", lines_swap(16, crossing=True), planner, {}))
        out.append((f"box40-{planner}", box_swap(40), planner, {}))
    for seed in range(1, 11):
        out.append((f"antipodal20-jitter5cm-seed{seed}-nbs", antipodal(20, 0.05, seed), "nbs", {}))
    for n in (50, 100):
        for planner in ("nbs", "decentral"):
            out.append((f"antipodal{n}-{planner}", antipodal(n), planner, {}))
    return out


def run_case(case: str, source, planner: str, overrides: dict) -> dict:
    """Run one case (serial local solves) and write its run directory; the row of results.csv."""
    from nbsdmpc import rundir, scenario
    from nbsdmpc.planning import make_planner
    from nbsdmpc.simulate import simulate
    out = RUNS / case
    if (out / "metrics.json").exists():
        metrics = json.loads((out / "metrics.json").read_text())
    else:
        sc = (scenario.load(source) if isinstance(source, str)
              else scenario.from_dict(copy.deepcopy(source), source=f"<{case}>"))
        start = time.perf_counter()
        result = simulate(sc, make_planner(planner, workers=1, **overrides), progress=False)
        metrics, _ = rundir.write(result, out)
        metrics = {**metrics, "wall_s": time.perf_counter() - start}
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return {"case": case, "planner": planner, "n_agents": metrics["n_agents"], **{k: metrics.get(k) for k in KEYS}}


def write_report(rows: list[dict]) -> None:
    with open(HERE / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    load = os.getloadavg()
    lines = ["# Safety of the hard collision constraints", "",
             "Generated by `python reports/safety/make_report.py` (each run serial, two at a time; load average "
             f"at the end {load[0]:.1f}). Collisions are the continuous-time checker's; `deadlocked` = drones "
             "farther than goal_tolerance from their slot at the end; `infeasible` = drone-steps whose committed "
             "plans came closer than d_safe (planes relaxed, counted); `rejected` = solved plans the guard refused.",
             "", "| case | N | success | collision pairs | min sep. (m) | mission (s) | deadlocked | fallbacks | "
             "infeasible | slack (m) | rejected | s/step (mean) |", "|" + "---|" * 12]
    for r in rows:
        f = (lambda v, fmt="{:.2f}": "–" if v is None or v == "" else fmt.format(float(v)))
        lines.append(f"| {r['case']} | {r['n_agents']} | {r['success']} | {r['collision_pairs']} | "
                     f"{f(r['min_separation_m'])} | {f(r['mission_time_s'], '{:.1f}')} | {r['deadlocked_drones']} | "
                     f"{r['solver_failures']} | {r['infeasible_steps']} | {f(r['slack_max_m'], '{:.3f}')} | "
                     f"{r['unsafe_plans_rejected']} | {f(r['compute_time_per_step_s'], '{:.3f}')} |")
    lines += spread(rows)
    hard = [r for r in rows if "penalty" not in r["case"]]
    lines += ["", f"Hard-constraint cases: {len(hard)}, with a collision: "
              f"{sum(int(r['collision_pairs'] or 0) > 0 for r in hard)}; not arrived: "
              f"{sum(int(r['deadlocked_drones'] or 0) > 0 for r in hard)}."]
    (HERE / "report.md").write_text("\n".join(lines) + "\n")


def spread(rows: list[dict]) -> list[str]:
    """Markdown lines: over the seeds of each repeated case (names with -seedN-), how many succeeded and
    collided, and the minimum separation's mean, standard deviation and smallest value."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if re.search(r"-seed\d+-", r["case"]):
            groups.setdefault(re.sub(r"-seed\d+-", "-seed*-", r["case"]), []).append(r)
    if not groups:
        return []
    out = ["", "Over the seeds of the repeated cases (one run is one draw):", "",
           "| cases | runs | success | with a collision | min sep. mean ± sd (m) | min sep. smallest (m) |",
           "|---|---|---|---|---|---|"]
    for name, group in groups.items():
        sep = np.array([float(r["min_separation_m"]) for r in group])
        out.append(f"| {name} | {len(group)} | {sum(str(r['success']) == 'True' for r in group)} | "
                   f"{sum(int(r['collision_pairs'] or 0) > 0 for r in group)} | {sep.mean():.2f} ± {sep.std(ddof=1) if len(sep) > 1 else 0:.2f} | "
                   f"{sep.min():.2f} |")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="run only the cases whose name starts with this")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--report-only", action="store_true", help="write the report from the finished runs")
    args = parser.parse_args(argv)
    todo = [] if args.report_only else [c for c in cases() if c[0].startswith(args.only)]
    rows = {}
    with ProcessPoolExecutor(max(args.processes, 1)) as pool:
        futures = {pool.submit(run_case, *c): c[0] for c in todo}
        for future, case in futures.items():
            rows[case] = future.result()
            print(f"{case}: {rows[case]}", flush=True)
    done = [run_case(*c) for c in cases() if (RUNS / c[0] / "metrics.json").exists()]
    write_report(done)
    return 0


if __name__ == "__main__":
    sys.exit(main())
