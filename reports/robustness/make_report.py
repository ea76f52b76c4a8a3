"""Robustness study (issue 8): wind, dropout and communication loss; writes reports/robustness/report.md.

    python reports/robustness/make_report.py [--out reports/robustness] [--workers 2]

Runs, each a full run directory under OUT/runs/ checked by the continuous-time checker (nbsdmpc check):
  - wind_gusts: NBS-DMPC (with its wind estimate, as the scenario says, and without) and decentralized
    MPC, in the scenario's wind and in calm air (the same scenario with [wind] removed);
  - antipodal_circle with 8 drones, calm and in the same wind: both planners, with the wind estimate;
  - dropout: NBS-DMPC and decentralized MPC, two drones lost mid-show;
  - antipodal_circle with 8 drones at 0 %, 10 %, 30 % packet loss per link per step: NBS-DMPC (and
    decentralized MPC at 0 % and 30 %).
About 15 minutes on 2 idle cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


from nbsdmpc.io import rundir
from nbsdmpc.io.files import atomic_open
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.problem.faults import Faults
from nbsdmpc.sim.closed_loop import simulate

NAMES = {"nbs": "NBS-DMPC", "decentral": "decentralized"}


def run(sc, planner: str, out: Path, workers: int, **options) -> dict:
    """One checked run; its metrics plus the wall time."""
    start = time.perf_counter()
    result = simulate(sc, make_planner(planner, workers=workers, **options), progress=False)
    values, report = rundir.write(result, out)
    values = dict(values, wall_s=time.perf_counter() - start, checker_ok=report.ok,
                  violations=[v.describe() for v in report.violations[:3]])
    print(f"{out.name}: tracking {values['tracking_error_m']:.3f} m, collisions {values['collision_rate_pct']} %, "
          f"ok {report.ok}, {values['wall_s']:.0f} s", flush=True)
    return values


def wind_study(out: Path, workers: int) -> list[dict]:
    windy = scenario.load("wind_gusts")
    calm = dataclasses.replace(windy, wind=None)
    rows = []
    for label, sc, planner, options in [
        ("calm", calm, "nbs", {}), ("wind", windy, "nbs", {}), ("wind, no estimate", windy, "nbs", {"wind_estimate": False}),
        ("calm", calm, "decentral", {}), ("wind", windy, "decentral", {}),
        ("wind, with estimate", windy, "decentral", {"wind_estimate": True}),
    ]:
        name = f"wind_gusts-{planner}-{label.replace(', ', '-').replace(' ', '_')}"
        rows.append({"case": label, "planner": planner, **run(sc, planner, out / name, workers, **options)})
    return rows


def crossing_study(out: Path, workers: int) -> list[dict]:
    """8 drones crossing the centre (antipodal_circle) in calm air and in wind_gusts' wind, both planners
    with the wind estimate: here the drones interact, so bargaining matters."""
    calm = scenario.load("antipodal_circle", n_agents=8)
    windy = dataclasses.replace(calm, wind=scenario.load("wind_gusts").wind)
    rows = []
    for label, sc in (("calm", calm), ("wind", windy)):
        for p in ("nbs", "decentral"):
            rows.append({"case": label, "planner": p,
                         **run(sc, p, out / f"crossing-{label}-{p}", workers, wind_estimate=True)})
    return rows


def dropout_study(out: Path, workers: int) -> list[dict]:
    sc = scenario.load("dropout")
    return [{"case": "2 of 12 drop out", "planner": p, **run(sc, p, out / f"dropout-{p}", workers)}
            for p in ("nbs", "decentral")]


def comm_study(out: Path, workers: int) -> list[dict]:
    base = scenario.load("antipodal_circle", n_agents=8)
    rows = []
    for loss in (0.0, 0.1, 0.3):
        sc = dataclasses.replace(base, faults=Faults(comm_loss=loss))
        for p in ("nbs", "decentral") if loss != 0.1 else ("nbs",):
            rows.append({"case": f"{loss:.0%} loss", "planner": p,
                         **run(sc, p, out / f"comm-{int(loss * 100)}-{p}", workers)})
    return rows


def _cell(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def table(rows: list[dict], extra: list[tuple[str, str, str]]) -> str:
    head = ["case", "planner", "tracking (m)", "collisions (%)", "min sep. (m)", "checker", "mission (s)",
            "solver fallbacks"] + [e[0] for e in extra] + ["s / step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["case"], NAMES[r["planner"]], _cell(r["tracking_error_m"], ".3f"),
                 _cell(r["collision_rate_pct"], ".3g"), _cell(r["min_separation_m"], ".2f"),
                 "ok" if r["checker_ok"] else "; ".join(r["violations"])[:80], _cell(r["mission_time_s"], ".1f"),
                 str(r["solver_failures"])]
        cells += [_cell(r.get(key), fmt) for _, key, fmt in extra]
        cells.append(_cell(r["compute_time_per_step_s"], ".2f"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def delta(rows: list[dict], planner: str, case: str) -> float:
    calm = next(r for r in rows if r["planner"] == planner and r["case"] == "calm")
    windy = next(r for r in rows if r["planner"] == planner and r["case"] == case)
    return windy["tracking_error_m"] - calm["tracking_error_m"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("reports/robustness"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--studies", default="wind,crossing,dropout,comm",
                        help="studies to run; the others are read from OUT/results.json")
    args = parser.parse_args()
    runs = args.out / "runs"
    studies = {"wind": wind_study, "crossing": crossing_study, "dropout": dropout_study, "comm": comm_study}
    saved = args.out / "results.json"
    results = json.loads(saved.read_text()) if saved.is_file() else {}
    for name in [n for n in args.studies.split(",") if n]:  # --studies "" only rewrites report.md
        results[name] = studies[name](runs, args.workers)
    with atomic_open(saved) as fh:
        json.dump(results, fh, indent=2)
    wind, cross, drop, comm = (results[k] for k in ("wind", "crossing", "dropout", "comm"))
    studied = {"wind_gusts": wind, "wind while crossing": cross, "dropout": drop, "communication loss": comm}
    unsafe = [f"{study}, {r['case']} ({r['collision_rate_pct']:.3g} % of the drones, min separation "
              f"{r['min_separation_m']:.2f} m)" for study, rows in studied.items() for r in rows
              if r["planner"] == "nbs" and r["collision_rate_pct"] > 0]
    verdict = ("NBS-DMPC: 0 collisions by the checker in every run above." if not unsafe else
               f"NBS-DMPC collided (by the checker) in: {', '.join(unsafe)}.")
    iters = [("bargaining it. mean", "bargaining_iterations_mean", ".2f"), ("it. max", "bargaining_iterations_max", "d")]
    text = f"""# Robustness: wind, dropout, communication loss

Produced by `python reports/robustness/make_report.py` (one run each, seed 0; safety by the
continuous-time checker on the written trajectory.csv, as `nbsdmpc check reports/robustness/runs/NAME`).
Compute times are wall times per control step with {args.workers} worker processes on a shared 2-core machine:
upper bounds.

**{verdict}**

## Wind (`wind_gusts`: 12 unicycles, 3.2 m/s mean wind, gusts σ = 1.5 m/s per axis, τ = 2 s, |w| ≤ 5 m/s)

{table(wind, [("mean wind (m/s)", "wind_speed_mean_m_s", ".2f"), ("max wind (m/s)", "wind_speed_max_m_s", ".2f")])}

Tracking error added by the wind: NBS-DMPC with its wind estimate **{delta(wind, "nbs", "wind"):+.3f} m**,
NBS-DMPC without the estimate {delta(wind, "nbs", "wind, no estimate"):+.3f} m, decentralized MPC
**{delta(wind, "decentral", "wind"):+.3f} m** (seed 003 reports +0.05 m for NBS-DMPC and +0.2 m for
decentralized MPC). The gain is the estimate's, not the bargaining's: decentralized MPC with the same
predictor (`wind_estimate = true`) adds {delta(wind, "decentral", "wind, with estimate"):+.3f} m. The
scenario gives the estimate to NBS-DMPC only, as seed 003 describes.

In `wind_gusts` the drones never come within the collision penalty's reach of each other, so
NBS-DMPC's bargaining leaves every plan as it is and it flies exactly like decentralized MPC.
A mission time is given when every drone is within the goal tolerance of its slot from then to the end.

## Wind while crossing (`antipodal_circle`, 8 drones, the same wind; both planners with the estimate)

{table(cross, iters + [("mean wind (m/s)", "wind_speed_mean_m_s", ".2f")])}

Tracking error added by the wind: NBS-DMPC **{delta(cross, "nbs", "wind"):+.3f} m**, decentralized MPC
**{delta(cross, "decentral", "wind"):+.3f} m**. Tracking error here mostly measures the detours around
the centre. The hard constraints keep drones apart when the plant flies the plans; the wind moves it off
them (docs/safety.md, "What breaks the guarantee"), so this case lies outside the guarantee.

## Dropout (`dropout`: 12 unicycles, drone 0 lost at 5 s, drone 6 at 16 s; both brake and hover)

{table(drop, [("dropped", "dropped_drones", "d")])}

Tracking error and mission time count the drones still in the show; the checker checks every approach
to the hovering drones (they stay in trajectory.csv).

## Communication loss (`antipodal_circle`, 8 drones crossing the centre)

{table(comm, iters + [("age of info. mean (steps)", "info_age_mean_steps", ".2f"),
                      ("max", "info_age_max_steps", "d"),
                      ("lost (%)", "messages_lost_pct", ".1f")])}

Each directed link loses each step's plan with the given probability; the receiver flies against the
last plan it received, shifted by its age and moved to start at the neighbour's measured position, and
widens the margin by 50 % of d_safe for plans older than 3 steps. At 0 % loss, NBS-DMPC's tracking
error comes mostly from its detours in the symmetric standoff at the centre. The losses break that
symmetry, so its error falls. This is one seed, not a trend.
"""
    with atomic_open(args.out / "report.md") as fh:
        fh.write(text)
    print(f"wrote {args.out / 'report.md'}")


if __name__ == "__main__":
    main()
