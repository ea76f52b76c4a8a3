"""Per-QP solve time of the conic plugins and serial vs process executor for the QP planners.

    python benchmarks/qp_solvers.py [--agents 50] [--steps 50]

Runs random_transition for each planner x solver (serial) and the default solver with 2 worker
processes, printing the mean / p95 time of one drone's QP call, the fleet's wall time per step and the
failed solves. Times depend on the machine's load: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse

import numpy as np

from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate


def measure(planner: str, agents: int, steps: int, **options) -> str:
    sc = scenario.load("random_transition", n_agents=agents)
    result = simulate(sc, make_planner(planner, **options), n_steps=steps, progress=False)
    qp_ms = np.concatenate([i.agent_solve_s for i in result.infos]) * 1e3
    step_s = np.array([i.compute_time_s for i in result.infos])
    failed = sum(i.failed_solves for i in result.infos)
    label = ", ".join(f"{k}={v}" for k, v in options.items())
    return (f"| {planner} | {label} | {qp_ms.mean():.2f} | {np.percentile(qp_ms, 95):.2f} | "
            f"{step_s.mean() * 1e3:.0f} | {failed} |")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--agents", type=int, default=50)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--planners", default="qp-dmpc,bvc")
    parser.add_argument("--solvers", default="daqp,qpoases,osqp")
    args = parser.parse_args()
    print("| planner | options | QP mean (ms) | QP p95 (ms) | step wall (ms) | failed solves |")
    print("|---|---|---|---|---|---|")
    for planner in args.planners.split(","):
        for solver in args.solvers.split(","):
            print(measure(planner, args.agents, args.steps, solver=solver, workers=1), flush=True)
        print(measure(planner, args.agents, args.steps, workers=2), flush=True)


if __name__ == "__main__":
    main()
