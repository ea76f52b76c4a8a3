"""NBS-DMPC time per control step: serial vs worker processes vs Ray actors, on one machine.

    python benchmarks/ray_overhead.py [--scenario star_to_spiral] [--agents 25] [--steps 30] [--workers 2]

Runs the same closed loop with each executor, prints the median / p95 planner wall time per step, the
median time of one agent's local solves in a step ("agent ms", measured where it ran), the mean
bargaining iterations, and checks that the trajectories are identical; then the round trip of
one call with nothing to solve (the executor's own cost per bargaining iteration). The Ray runs start a
local Ray (its start-up is in "total s", not in the per-step times). Times depend on the machine's load,
printed too.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nbsdmpc.io import rundir
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate


def measure(sc, steps: int, **options):
    """The run and its wall time including the executor's start-up and shutdown."""
    start = time.perf_counter()
    result = simulate(sc, make_planner("nbs", **options), n_steps=steps, progress=False)
    return result, time.perf_counter() - start


def round_trip_ms(sc, calls: int = 200, **options) -> float:
    """Median wall time of executor.solve([]): one message to every worker and back, no solve."""
    from nbsdmpc.planners.fleet import Fleet, LocalSettings
    from nbsdmpc.problem.reference import build

    fleet = Fleet(sc, build(sc), LocalSettings(**options))
    try:
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            fleet.executor.solve([])
            times.append(time.perf_counter() - start)
        return 1e3 * float(np.median(times))
    finally:
        fleet.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="star_to_spiral")
    parser.add_argument("--agents", type=int, default=25)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    sc = scenario.load(args.scenario, n_agents=args.agents)
    runs = {"serial (workers 1)": {"workers": 1},
            f"process (workers {args.workers})": {"workers": args.workers},
            f"ray (local, {args.workers} actors)": {"workers": args.workers, "executor": "ray"}}
    load = rundir.load_average()
    print(f"{args.scenario}, N = {args.agents}, {args.steps} steps")
    print(f"{'executor':28s} {'median s/step':>13s} {'p95 s/step':>10s} {'agent ms':>8s} {'iterations':>10s} "
          f"{'total s':>8s}  same")
    first = None
    for label, options in runs.items():
        result, total = measure(sc, args.steps, **options)
        step_s = np.array([i.compute_time_s for i in result.infos])
        iterations = np.mean([i.iterations for i in result.infos])
        agent_ms = 1e3 * np.median(np.concatenate([i.agent_solve_s for i in result.infos]))
        first = first or result
        same = np.array_equal(result.states, first.states)
        print(f"{label:28s} {np.median(step_s):13.3f} {np.percentile(step_s, 95):10.3f} {agent_ms:8.2f} {iterations:10.2f} "
              f"{total:8.1f}  {same}")
    for label, options in list(runs.items())[1:]:
        print(f"round trip, {label}: {round_trip_ms(sc, **options):.2f} ms per call")
    print(rundir.load_note(load, rundir.load_average()))


if __name__ == "__main__":
    main()
