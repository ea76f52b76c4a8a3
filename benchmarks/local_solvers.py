"""Ipopt against Gauss-Newton SQP on the same recorded local problems (run from the repo root).

    python benchmarks/local_solvers.py [--agents 100] [--steps 130] [--out reports/gn_sqp]

1. Records every local problem of an NBS-DMPC run of star_to_spiral (Ipopt, one process).
2. Replays them, in order, through each solver (each with its own per-agent warm starts): Ipopt, GN-SQP
   with DAQP (CasADi VM), GN-SQP with qpOASES, GN-SQP compiled (codegen). Per solve: CPU time
   (time.process_time around `solve`, robust on a loaded machine), wall time, iterations, success, and
   Jhat against Ipopt's. The compiled solver's time is split into its calls (profile).
Writes solvers.md and solvers.json; the load average before and after goes into both.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nbsdmpc.io import rundir
from nbsdmpc.models import make_model
from nbsdmpc.ocp.gn_sqp import GaussNewtonSQP
from nbsdmpc.ocp.local import LocalOCP
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate


def record(n: int, steps: int):
    """(model, shape, problems) of an NBS-DMPC run with Ipopt, every local solve in order."""
    problems, shapes = [], set()
    original = LocalOCP.solve

    def solve(self, prob):
        shapes.add(self.shape)
        problems.append(prob)
        return original(self, prob)

    LocalOCP.solve = solve
    try:
        sc = scenario.load("star_to_spiral", n_agents=n)
        simulate(sc, make_planner("nbs", workers=1), progress=False, n_steps=steps)
    finally:
        LocalOCP.solve = original
    (shape,) = shapes
    return sc.make_model(), shape, problems


class Profiled:
    """Accumulates the time spent in one buffered call."""

    def __init__(self, inner, totals: dict, name: str):
        self.inner, self.totals, self.name = inner, totals, name

    def __call__(self, **args):
        start = time.process_time()
        out = self.inner(**args)
        self.totals[self.name] = self.totals.get(self.name, 0.0) + time.process_time() - start
        self.totals[self.name + "_calls"] = self.totals.get(self.name + "_calls", 0) + 1
        return out

    def stats(self):
        return self.inner.stats()


def replay(solver, problems) -> dict:
    cpu, wall, iters, ok, jhat, penalty = [], [], [], [], [], []
    for prob in problems:
        start = time.process_time()
        sol = solver.solve(prob)
        cpu.append(time.process_time() - start)
        wall.append(sol.solve_time_s)
        iters.append(sol.iterations)
        ok.append(sol.success)
        jhat.append(sol.Jhat)
        penalty.append(sol.P)
    return {k: np.array(v) for k, v in (("cpu", cpu), ("wall", wall), ("iterations", iters), ("success", ok),
                                          ("jhat", jhat), ("P", penalty))}


def summary(name: str, r: dict, ref: dict) -> dict:
    rel = (r["jhat"] - ref["jhat"]) / np.maximum(1.0, np.abs(ref["jhat"]))
    return {
        "solver": name, "solves": int(len(r["cpu"])),
        "cpu_median_ms": 1e3 * float(np.median(r["cpu"])), "cpu_p95_ms": 1e3 * float(np.percentile(r["cpu"], 95)),
        "cpu_mean_ms": 1e3 * float(np.mean(r["cpu"])),
        "wall_median_ms": 1e3 * float(np.median(r["wall"])), "wall_p95_ms": 1e3 * float(np.percentile(r["wall"], 95)),
        "iterations_mean": float(np.mean(r["iterations"])), "iterations_p95": float(np.percentile(r["iterations"], 95)),
        "iterations_max": int(np.max(r["iterations"])), "failures": int(np.sum(~r["success"])),
        "jhat_rel_diff_median": float(np.median(rel)), "jhat_rel_diff_p95_abs": float(np.percentile(np.abs(rel), 95)),
        "jhat_higher_1e-4": int(np.sum(rel > 1e-4)), "jhat_lower_1e-4": int(np.sum(rel < -1e-4)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=100)
    ap.add_argument("--steps", type=int, default=130)
    ap.add_argument("--out", default="reports/gn_sqp")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_start = rundir.load_average()
    model, shape, problems = record(args.agents, args.steps)
    model = make_model(model.name, model.dt, dict(model.limits))
    gn_shape = replace(shape, solver="gn-sqp")
    compiled = GaussNewtonSQP(model, replace(gn_shape, codegen=True))  # compile (or load) before timing
    totals: dict = {}
    for attr in ("qp_data", "qp", "evaluate"):
        setattr(compiled, attr, Profiled(getattr(compiled, attr), totals, attr))
    solvers = [("Ipopt (MUMPS)", LocalOCP(model, shape)), ("GN-SQP, DAQP", GaussNewtonSQP(model, gn_shape)),
               ("GN-SQP, qpOASES", GaussNewtonSQP(model, gn_shape, qp_solver="qpoases")),
               ("GN-SQP, DAQP, compiled", compiled)]
    results = {name: replay(solver, problems) for name, solver in solvers}
    load_end = rundir.load_average()
    ref = results["Ipopt (MUMPS)"]
    rows = [summary(name, r, ref) for name, r in results.items()]
    conflict = ref["P"] > 0  # Ipopt's plan has a penalty: a conflict with a neighbour, obstacle or the workspace
    n = len(problems)
    profile = {k: (1e3 * v / n if not k.endswith("_calls") else v / n) for k, v in totals.items()}
    profile["total_cpu_ms"] = 1e3 * float(np.mean(results["GN-SQP, DAQP, compiled"]["cpu"]))
    result = {"agents": args.agents, "steps": args.steps, "solves": n, "solves_with_penalty": int(conflict.sum()),
              "load": rundir.load_note(load_start, load_end), "machine": rundir.versions(), "rows": rows,
              "compiled_profile_per_solve": profile}
    rundir.write_json(out / "solvers.json", result)
    lines = [
        "# Local solvers: Ipopt against Gauss-Newton SQP on the same problems",
        "",
        f"Produced by `python benchmarks/local_solvers.py --agents {args.agents} --steps {args.steps}`: every local "
        f"problem of an NBS-DMPC run of `star_to_spiral` (N = {args.agents}, {args.steps} steps, Ipopt) recorded, "
        f"{n} solves ({int(conflict.sum())} with P > 0 at Ipopt's solution), then replayed in order through each solver with its own "
        "warm starts. One process, measured in this one run on a shared 2-core machine "
        f"({result['load']}); CPU time is time.process_time around `solve`.",
        "",
        "| solver | CPU median (ms) | CPU p95 (ms) | CPU mean (ms) | wall median (ms) | iterations mean / p95 / max "
        "| failures | Jhat vs Ipopt: median rel. diff | higher / lower by > 1e-4 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['solver']} | {r['cpu_median_ms']:.3f} | {r['cpu_p95_ms']:.3f} | {r['cpu_mean_ms']:.3f} | "
                     f"{r['wall_median_ms']:.3f} | {r['iterations_mean']:.2f} / {r['iterations_p95']:.0f} / "
                     f"{r['iterations_max']} | {r['failures']} | {r['jhat_rel_diff_median']:.1e} | "
                     f"{r['jhat_higher_1e-4']} / {r['jhat_lower_1e-4']} |")
    p = profile
    lines += ["", "Where the compiled GN-SQP spends its CPU time, per solve (ms): "
              f"H, g, c, C (one call per iteration, {p.get('qp_data_calls', 0):.2f} calls) {p.get('qp_data', 0):.3f}; "
              f"DAQP {p.get('qp', 0):.3f}; objective and rollout ({p.get('evaluate_calls', 0):.2f} calls) "
              f"{p.get('evaluate', 0):.3f}; the rest (Python: packing, warm start, loop, LocalSolution) "
              f"{p['total_cpu_ms'] - p.get('qp_data', 0) - p.get('qp', 0) - p.get('evaluate', 0):.3f} of "
              f"{p['total_cpu_ms']:.3f}.", ""]
    rundir.atomic_write_text(out / "solvers.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
