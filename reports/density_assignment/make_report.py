"""Seed 002's relative flight distance: QP DMPC over centralized SCP, without and with target assignment,
at 0.5 / 2 / 4 drones per m^3; writes reports/density_assignment/report.md, results.json, distance.png.

    python reports/density_assignment/make_report.py [--agents 20] [--trials 5] [--densities 0.5,2,4]

Every cell (density, assignment, planner) is one `nbsdmpc sweep` of density_transition.toml (beside this
file) with --density and --assignment, run serially in this process, under OUT/sweeps/; the sweeps'
CSVs are the per-trial cache: a rerun only runs the trials not yet there, then rewrites the report.
Trial t uses seed t for every cell, so the assignments and planners of one trial see the same starts
and the same set of goals. The generator feasibility table (largest separation placed) is recomputed.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np

from nbsdmpc.errors import InputError
from nbsdmpc.io import rundir
from nbsdmpc.io.files import atomic_open
from nbsdmpc.problem import scenario
from nbsdmpc.problem.assignment import assign, total_distance
from nbsdmpc.studies.sweep import SweepConfig, read_rows, sweep

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
STUDY = HERE / "density_transition.toml"
STUDY_NAME = str(STUDY.relative_to(ROOT))  # as the sweeps' CSVs name it: the same in every checkout (cwd = ROOT)
METHODS = ("fixed", "swap", "hungarian")  # fixed = the seed's "no assignment", swap = its intelligent one
PLANNERS = ("qp-dmpc", "scp")
SEED_002 = {0.5: (1.08, 1.02), 2.0: (1.15, 1.06), 4.0: (1.22, 1.09)}  # (without, with) assignment
STUDY_SEPARATION = tomllib.loads(STUDY.read_text())["agents"]["start"]["separation"]  # m, starts and goals
SEPARATIONS = np.round(np.arange(0.35, 0.801, 0.025), 3)  # the feasibility grid (m, ellipsoidal)


def cell_dir(out: Path, density: float, method: str, planner: str) -> Path:
    return out / "sweeps" / f"d{density:g}-{method}-{planner}"


def study(args) -> int:
    """Run (or resume) every cell's sweep, serially, one trial at a time; returns the trials it ran."""
    ran = 0
    for density in args.densities:
        for method in METHODS:
            for planner in PLANNERS:
                config = SweepConfig(STUDY_NAME, (planner,), (args.agents,), args.trials, executor="serial",
                                     out=cell_dir(args.out, density, method, planner), density=density,
                                     assignment=method, workers=1, progress=False)
                start = time.perf_counter()
                before = len(rows_of(args.out, density, method, planner, args.trials))
                rows = sweep(config)
                ran += len(rows) - before
                print(f"density {density:g}, {method:9s} {planner:7s}: {sum(r['success'] in (True, 'true') for r in rows)}"
                      f"/{len(rows)} successful ({time.perf_counter() - start:.0f} s)", flush=True)
    return ran


def rows_of(out: Path, density: float, method: str, planner: str, trials: int) -> dict[int, dict]:
    """The finished trials of one cell (none before its sweep ran)."""
    rows = read_rows(cell_dir(out, density, method, planner) / "sweep.csv", STUDY_NAME, (planner,), density, method)
    return {r["trial"]: r for r in rows if r["trial"] < trials}


def _length(row: dict | None) -> float | None:
    return float(row["total_length_m"]) if row and not row["error"] and row["total_length_m"] != "" else None


def _ok(row: dict | None) -> bool:
    return bool(row) and row["success"] == "true"


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def straight_lines(args, density: float) -> dict[str, float]:
    """Mean over the trials of the straight-line Σ‖goal − start‖ under each assignment (a lower bound)."""
    sums = {m: [] for m in METHODS}
    for t in range(args.trials):
        sc = scenario.load(STUDY, n_agents=args.agents, seed=t, density=density)
        for m in METHODS:
            sums[m].append(total_distance(sc.starts, sc.show[0].slots, assign(m, sc.starts, sc.show[0].slots)))
    return {m: float(np.mean(v)) for m, v in sums.items()}


def cell(args, density: float) -> dict:
    """Per assignment: lengths, success and the ratios of one density (see the report for the definitions)."""
    data = {(m, p): rows_of(args.out, density, m, p, args.trials) for m in METHODS for p in PLANNERS}
    scp_fixed = data["fixed", "scp"]
    out = {"straight_line_m": straight_lines(args, density)}
    for m in METHODS:
        qp, scp = data[m, "qp-dmpc"], data[m, "scp"]
        trials = range(args.trials)
        pairs = [(_length(qp.get(t)), _length(scp.get(t))) for t in trials]
        both = [(q, s) for q, s in pairs if q is not None and s is not None]
        both_ok = [(_length(qp[t]), _length(scp[t])) for t in trials if _ok(qp.get(t)) and _ok(scp.get(t))]
        vs_fixed = [(_length(qp.get(t)), _length(scp_fixed.get(t))) for t in trials]
        vs_fixed = [(q, s) for q, s in vs_fixed if q is not None and s is not None]
        out[m] = {
            "trials": args.trials, "paired": len(both), "paired_successful": len(both_ok),
            "qp_length_m": _mean(q for q, _ in both), "scp_length_m": _mean(s for _, s in both),
            "qp_success": sum(_ok(qp.get(t)) for t in trials), "scp_success": sum(_ok(scp.get(t)) for t in trials),
            "qp_arrived": sum(bool(qp.get(t)) and qp[t]["arrived"] == "true" for t in trials),
            "scp_failed_solve": sum(bool(scp.get(t)) and int(scp[t]["failed_solves"] or 0) > 0 for t in trials),
            "ratio_per_trial": _mean(q / s for q, s in both),
            "ratio_of_means": (np.mean([q for q, _ in both]) / np.mean([s for _, s in both])) if both else None,
            "ratio_per_trial_successful": _mean(q / s for q, s in both_ok),
            "ratio_vs_scp_fixed": _mean(q / s for q, s in vs_fixed),
            "qp_cpu_s": _mean(float(r["cpu_time_s"]) for r in qp.values() if r["cpu_time_s"] != ""),
            "scp_cpu_s": _mean(float(r["cpu_time_s"]) for r in scp.values() if r["cpu_time_s"] != ""),
            "wall_s": sum(float(r["wall_time_s"]) for d in (qp, scp) for r in d.values()),
        }
    for m in ("swap", "hungarian"):  # with vs without assignment: reduction of the mean total length
        for key in ("qp_length_m", "scp_length_m"):
            a, b = out[m][key], out["fixed"][key]
            out[m][f"{key[:-9]}_reduction"] = None if a is None or b is None else 1 - a / b
    return out


def feasibility(args) -> list[dict]:
    """Per fleet size (the study's and 50) and density: the largest grid separation at which every trial's
    starts and goals could be placed, with this study's margin 0 and with random_transition's margin r_min."""
    raw = tomllib.loads(STUDY.read_text())
    result = []
    for n in sorted({args.agents, 50}):
        for density in args.densities:
            best = {margin: largest_separation(raw, n, density, margin, args.trials) for margin in (0.0, 0.35)}
            result.append({"agents": n, "density": density, "side_m": (n / density) ** (1 / 3),
                           "max_separation_margin0_m": best[0.0], "max_separation_margin_rmin_m": best[0.35]})
    return result


def largest_separation(raw: dict, n: int, density: float, margin: float, trials: int) -> float | None:
    """The largest separation of SEPARATIONS (None: not even the first) placed for seeds 0 .. trials-1."""
    best = None
    for sep in SEPARATIONS:
        table = json.loads(json.dumps(raw))
        for spec in (table["agents"]["start"], table["show"][0]["formation"]):
            spec.update(separation=float(sep), margin=margin)
        try:
            for t in range(trials):
                scenario.from_dict(table, n_agents=n, seed=t, density=density)
        except InputError:
            break
        best = float(sep)
    return best


def _separation(value: float | None) -> str:
    if value is None:
        return "–"
    return f"≥ {value:.2f} m" if value >= SEPARATIONS[-1] else f"{value:.3f} m"


def _fill(separation: float, results: dict) -> str:
    """Volume fraction of the disjoint ellipsoids of semi-axes s/2, s/2, c s/2 (c = 2) at each density."""
    one = 4 / 3 * np.pi * (separation / 2) ** 3 * 2.0
    return " / ".join(f"{100 * c['density'] * one:.0f} %" for c in results["cells"])


def _f(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    densities = [c["density"] for c in results["cells"]]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for index, (m, marker) in enumerate(zip(METHODS, "osd")):
        color = f"C{index}"
        axes[0].plot(densities, [c[m]["ratio_per_trial"] or np.nan for c in results["cells"]], marker + "-",
                     color=color, label=f"QP DMPC, {m}")
        axes[1].plot(densities, [c[m]["ratio_vs_scp_fixed"] or np.nan for c in results["cells"]], marker + "-",
                     color=color, label=f"QP DMPC, {m}")
        for p, style in (("qp", "-"), ("scp", "--")):
            axes[2].plot(densities, [c[m][f"{p}_length_m"] or np.nan for c in results["cells"]], marker + style,
                         color=color, label=f"{'QP DMPC' if p == 'qp' else 'SCP'}, {m}")
    seed = sorted(SEED_002.items())
    for ax in axes[:2]:
        ax.plot([d for d, _ in seed], [v[0] for _, v in seed], "kx:", label="seed 002, without")
        ax.plot([d for d, _ in seed], [v[1] for _, v in seed], "k+:", label="seed 002, with")
    axes[0].set_title("QP DMPC / SCP, same assignment")
    axes[1].set_title("QP DMPC / SCP with fixed assignment")
    axes[2].set_title("mean total length Σ‖Δp‖")
    axes[2].set_ylabel("m")
    for ax in axes:
        ax.set_xlabel("density (drones / m³)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def _series(cells: list[dict], method: str, key: str, fmt: str = ".2f", scale: float = 1.0) -> str:
    return " / ".join(_f(None if c[method][key] is None else scale * c[method][key], fmt) for c in cells)


def _trend(values: list[float | None]) -> str:
    values = [v for v in values if v is not None]
    if len(values) < 2:
        return "cannot be judged"
    if max(values) - min(values) < 0.01:
        return f"stays within 0.01 ({min(values):.3f} to {max(values):.3f})"
    if all(b > a for a, b in zip(values, values[1:])):
        return "grows with density"
    if all(b < a for a, b in zip(values, values[1:])):
        return "falls with density"
    return "does not change monotonically with density"


def reading(results: dict) -> str:
    """What the table says, from the measured figures (every number here comes from results)."""
    cells = results["cells"]
    dens = " / ".join(f"{c['density']:g}" for c in cells)
    line = {m: [c["straight_line_m"][m] for c in cells] for m in METHODS}
    cut = " / ".join(f"{100 * (1 - s / f):.0f}" for s, f in zip(line["swap"], line["fixed"]))
    near = " / ".join(f"{100 * (s / h - 1):.1f}" for s, h in zip(line["swap"], line["hungarian"]))
    flown = " / ".join(_f(c["swap"]["qp_length_m"] and 100 * (c["swap"]["qp_length_m"] / c["hungarian"]["qp_length_m"] - 1),
                          ".1f") for c in cells)
    fails = [f"{c['density']:g} /m³ `{m}`: QP DMPC {c[m]['qp_success']}/{c[m]['trials']} (arrived "
             f"{c[m]['qp_arrived']}), SCP {c[m]['scp_success']}/{c[m]['trials']}"
             for c in cells for m in METHODS
             if c[m]["qp_success"] < c[m]["trials"] or c[m]["scp_success"] < c[m]["trials"]]
    paragraphs = [
        f"- **Relative distance, same assignment** (densities {dens} /m³): without assignment (`fixed`) "
        f"{_series(cells, 'fixed', 'ratio_per_trial')} (seed 002: 1.08 / 1.15 / 1.22), with the swap "
        f"assignment {_series(cells, 'swap', 'ratio_per_trial')} (seed 002: 1.02 / 1.06 / 1.09), Hungarian "
        f"{_series(cells, 'hungarian', 'ratio_per_trial')}. Without assignment the ratio "
        f"{_trend([c['fixed']['ratio_per_trial'] for c in cells])}; with the swap it "
        f"{_trend([c['swap']['ratio_per_trial'] for c in cells])}. QP DMPC's extra distance comes from "
        "the detours around the drones it meets; with an assignment the drones hardly meet, so QP DMPC "
        "flies nearly SCP's paths.",
        f"- **With vs without assignment**: the swap shortens QP DMPC's mean total length by "
        f"{_series(cells, 'swap', 'qp_reduction', '.0f', 100)} % and SCP's by "
        f"{_series(cells, 'swap', 'scp_reduction', '.0f', 100)} %, far more than seed 002's 10–15 % "
        f"(or seed 004's 26 %). Most of it is the straight-line distance itself: the swap cuts "
        f"Σ‖g − s‖ by {cut} %, because with random goals the fixed assignment sends every drone across "
        "the cube; a reduction of 10–15 % would fit starts and goals that are already nearly matched, "
        "which seed 002 does not describe. Measured against SCP with the fixed assignment (one common "
        f"reference), QP DMPC with the swap flies {_series(cells, 'swap', 'ratio_vs_scp_fixed')} of it: "
        "below 1, since the assignment saves more than QP DMPC loses to SCP. Seed 002's table fits the "
        "same-assignment reading (its 'with' values are just above 1, like ours), but then the gap "
        "between its columns is not a reduction of the flight distance; read against one common reference "
        "it would be, but its 'with' column would then lie far below 1 on random transitions like "
        "these. Its 10–15 % fits neither reading exactly, so both are shown.",
        f"- **Swap against Hungarian**: the swap's straight-line sum is {near} % above the Hungarian one's "
        f"(which minimizes Σ‖g − s‖², not Σ‖g − s‖); QP DMPC flies {flown} % farther with the swap than "
        "with the Hungarian assignment.",
        "- **Success**: " + ("; ".join(fails) + ". " if fails else "every trial of every cell succeeded. ")
        + ("A QP DMPC trial that did not arrive flew less than it would have, so its ratio is an "
           "underestimate: see the *succ.* column. " if fails else "")
        + "SCP without assignment needs far more time as the density grows (table above): every crossing "
        "pair adds coupling rows.",
        f"- **Limits**: N = {results['agents']} (not 50: while choosing N, centralized SCP with the fixed "
        "assignment at 4 /m³ did not finish one N = 50 trial within 5 minutes, nor one N = 30 trial within "
        f"200 s, on the shared machine), {results['trials']} trials per cell, one separation "
        f"({STUDY_SEPARATION:g} m) for all densities. "
        f"At N = {results['agents']} a large share of the drones sit near the cube's faces. Centralized SCP minimizes "
        "Σ‖a‖², not length, and only to a local optimum, so it is a near-optimal reference, not a bound: "
        "a ratio can fall below 1.",
    ]
    return "\n".join(paragraphs)


def write_report(args, results: dict) -> None:
    n, trials = args.agents, args.trials
    lines = [
        "# Relative flight distance: QP DMPC over centralized SCP, with and without target assignment",
        "",
        f"Produced by `python reports/density_assignment/make_report.py --agents {n} --trials {trials}` "
        f"({results['written']}). {results['load_note']}; total trial wall time {results['wall_s'] / 60:.1f} min, "
        "one trial at a time in one process.",
        "",
        "## Set-up",
        "",
        f"`density_transition.toml` (beside this file) is `random_transition` (double integrators, h = 0.2 s, "
        f"K = 15, r_min = 0.35 m, c = 2, a_max = 1 m/s², v_max = 2 m/s, 20 s) with N = {n} drones in a cube "
        "of N / density m³ (`[workspace] density`, here set per cell by `--density`), random starts and random "
        "goals anywhere in the cube (`margin = 0`, so the density is the density of the starts and of the "
        f"goals) at least {STUDY_SEPARATION:g} m apart ellipsoidally. Trial t uses seed t in every cell: for one trial the "
        "starts and the goal set are the same for every assignment and both planners. Assignment per trial "
        "(`--assignment`): `fixed` (goal i to drone i: seed 002's \"no assignment\"), `swap` (seed 002/004's "
        "\"intelligent assignment\": swap the goals of pairs with u_ij · w_ij < 0 until none is left), "
        "`hungarian` (minimum Σ‖g − s‖², for reference). Planners: `qp-dmpc` and centralized `scp` "
        "(both with their defaults), each on exactly the assigned goals. Total length Σ‖Δp‖ over the fleet "
        "and success as in `nbsdmpc sweep` (within 5 cm of the goal at the end, no ellipsoidal distance "
        "below r_min − 0.05 m by the continuous-time checker, no failed solve).",
        "",
        f"**Why {STUDY_SEPARATION:g} m and not 0.75 m.** The generator places points by rejection sampling. The largest "
        "separation on a 0.025 m grid at which it placed the starts and goals of every trial:",
        "",
        "| N | density (/m³) | cube side (m) | margin 0 (this study) | margin r_min (as `random_transition`) |",
        "|---|---|---|---|---|",
    ]
    for f in results["feasibility"]:
        lines.append(f"| {f['agents']} | {f['density']:g} | {f['side_m']:.2f} | "
                     f"{_separation(f['max_separation_margin0_m'])} | {_separation(f['max_separation_margin_rmin_m'])} |")
    lines += [
        "",
        f"(“–”: not even r_min = 0.35 m; “≥ {SEPARATIONS[-1]:.2f}”: the top of the grid.) Points s apart "
        "ellipsoidally are centres of disjoint ellipsoids of semi-axes s/2 × s/2 × c s/2; at s = 0.75 m "
        f"these would fill {_fill(0.75, results)} of the cube, at s = {STUDY_SEPARATION:g} m "
        f"{_fill(STUDY_SEPARATION, results)}, and random sequential placement jams near 38 % (spheres). So "
        "seed 002's densities cannot be built with `random_transition`'s separation. The study uses one "
        f"separation, {STUDY_SEPARATION:g} m, at every density, so that density is the only thing that "
        "changes: about 0.1 m above r_min and just below the most that fits at 4 /m³ (table), far below what "
        "fits at 0.5 /m³. With `random_transition`'s margin of r_min, the sampling box is smaller than the "
        "workspace and 4 /m³ does not fit at any separation ≥ r_min; margin 0 puts starts and goals anywhere "
        "in the workspace (both planners constrain the positions to the workspace box).",
        "",
        "## Results",
        "",
        "Ratios: **same** = each trial's QP DMPC length over centralized SCP's with the *same* assignment, "
        "averaged over the trials (seed 002's \"with\" values just above 1 fit this reading); **of means** = ratio of the mean lengths; **succ.** = the same ratio "
        "over the trials where both planners succeeded (their count in brackets); **vs SCP fixed** = "
        "QP DMPC over SCP with the fixed assignment (one common reference for all columns, the other "
        "reading of seed 002). Seed 002 reports 1.08 / 1.15 / 1.22 without and 1.02 / 1.06 / 1.09 with "
        "assignment. Lengths are means over the trials both planners finished (no error).",
        "",
        "| density | assignment | straight line Σ‖g − s‖ (m) | QP DMPC length (m) | SCP length (m) | "
        "ratio same | of means | succ. | vs SCP fixed | seed 002 | QP DMPC success | SCP success | "
        "QP DMPC arrived | length reduction vs fixed: QP DMPC / SCP |",
        "|" + "---|" * 14,
    ]
    for c in results["cells"]:
        seed = SEED_002.get(c["density"])
        for m in METHODS:
            r = c[m]
            seed_cell = "–" if seed is None or m == "hungarian" else f"{seed[0 if m == 'fixed' else 1]:.2f}"
            red = ("–" if m == "fixed" else
                   f"{_f(r['qp_reduction'] and 100 * r['qp_reduction'], '.1f')} % / "
                   f"{_f(r['scp_reduction'] and 100 * r['scp_reduction'], '.1f')} %")
            lines.append(
                f"| {c['density']:g} | `{m}` | {c['straight_line_m'][m]:.1f} | {_f(r['qp_length_m'], '.1f')} | "
                f"{_f(r['scp_length_m'], '.1f')} | **{_f(r['ratio_per_trial'], '.3f')}** | "
                f"{_f(r['ratio_of_means'], '.3f')} | {_f(r['ratio_per_trial_successful'], '.3f')} "
                f"({r['paired_successful']}) | {_f(r['ratio_vs_scp_fixed'], '.3f')} | {seed_cell} | "
                f"{r['qp_success']}/{trials} | {r['scp_success']}/{trials} | {r['qp_arrived']}/{trials} | {red} |")
    seed_red = ", ".join(f"{100 * (1 - w / wo):.1f} %" for _, (wo, w) in sorted(SEED_002.items()))
    lines += [
        "",
        f"Seed 002's own columns imply a reduction of {seed_red} (same reference); it says \"approximately "
        "10–15 %\", seed 004 says 26 %. Mean CPU time per trial (s), QP DMPC / SCP:",
        "",
        "| density | " + " | ".join(f"`{m}`" for m in METHODS) + " |",
        "|---|---|---|---|",
    ]
    for c in results["cells"]:
        lines.append(f"| {c['density']:g} | " + " | ".join(
            f"{_f(c[m]['qp_cpu_s'], '.1f')} / {_f(c[m]['scp_cpu_s'], '.1f')}" for m in METHODS) + " |")
    lines += ["", "![relative flight distance and total length against density](distance.png)", "",
              "## Reading", "", reading(results), ""]
    with atomic_open(args.out / "report.md") as fh:
        fh.write("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE)
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--densities", type=lambda s: tuple(float(v) for v in s.split(",")), default=(0.5, 2.0, 4.0))
    parser.add_argument("--report-only", action="store_true", help="rewrite the report from the sweeps' CSVs")
    args = parser.parse_args()
    args.out = args.out.resolve()
    os.chdir(ROOT)  # the sweeps name the scenario relative to the checkout
    load_start = rundir.load_average()
    ran = 0 if args.report_only else study(args)
    cells = [{"density": d, **cell(args, d)} for d in args.densities]
    saved = args.out / "results.json"
    old = json.loads(saved.read_text()) if saved.is_file() else {}
    results = {"agents": args.agents, "trials": args.trials, "cells": cells, "feasibility": feasibility(args),
               "written": time.strftime("%Y-%m-%d %H:%M %Z"),
               "wall_s": sum(c[m]["wall_s"] for c in cells for m in METHODS),
               "load_note": (rundir.load_note(load_start, rundir.load_average()) if ran  # else: the run that did
                             else old.get("load_note", "load average not recorded"))}
    with atomic_open(saved) as fh:
        json.dump(results, fh, indent=2)
    plot(results, args.out / "distance.png")
    write_report(args, results)
    print(f"wrote {args.out / 'report.md'}")


if __name__ == "__main__":
    main()
