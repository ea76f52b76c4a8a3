"""docs/results.md, generated from the committed comparison reports (never typed by hand).

    python reports/make_results.py

Reads the metrics.csv and report.md of each comparison report in COMPARISONS and the sweep.csv of
reports/sweep_safety_random_transition, and writes the tables and the readings computed from them.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"
NAMES = {"nbs": "NBS-DMPC", "decentral": "decentralized MPC", "central": "centralized MPC", "qp-dmpc": "QP DMPC, soft",
         "qp-dmpc-hard": "QP DMPC, hard", "bvc": "BVC", "scp": "centralized SCP", "dec-scp": "decoupled SCP"}
SHOWS = (  # (report, its command), unicycle shows of the NBS-DMPC set-up
    ("antipodal_circle", "nbsdmpc compare antipodal_circle"),
    ("star_to_spiral_50", "nbsdmpc compare star_to_spiral --agents 50 --out reports/star_to_spiral_50"),
    ("star_to_spiral", "nbsdmpc compare star_to_spiral --planners nbs,decentral"),
)
TRANSITIONS = (  # double-integrator transitions of the QP DMPC set-up
    ("random_transition", "nbsdmpc compare random_transition --planners "
     "nbs,qp-dmpc,qp-dmpc-hard,bvc,decentral,central,scp,dec-scp --workers 1"),
    ("random_transition_100", "nbsdmpc compare random_transition --agents 100 --planners "
     "nbs,qp-dmpc,qp-dmpc-hard,bvc,decentral,dec-scp --workers 1 --out reports/random_transition_100"),
)
SWEEP = "sweep_safety_random_transition"


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def number(row: dict, key: str) -> float | None:
    value = row.get(key, "")
    return float(value) if value not in ("", None) else None


def cell(value: float | None, pattern: str = "{:.3f}") -> str:
    return "–" if value is None else pattern.format(value)


def started(report: str) -> str:
    """When the report's runs started (its report.md says)."""
    match = re.search(r"started (\d{4}-\d\d-\d\d)", (ROOT / "reports" / report / "report.md").read_text())
    return match.group(1) if match else "unknown date"


def verdict(row: dict) -> str:
    collisions = int(number(row, "collision_pairs") or 0)
    if collisions:
        return f"no: {collisions} colliding pairs"
    return "yes" if row.get("success") == "True" else "safe, not arrived" if row.get("complete") == "True" else "incomplete"


def heading(report: str, command: str, table: list[dict], columns: list[str]) -> list[str]:
    """The report's title line (size, command, date) and the table header."""
    return [f"### `{report}` (N = {table[0]['n_agents']}; `{command}`, {started(report)})", "",
            "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def show_table(report: str, command: str) -> list[str]:
    table = rows(ROOT / "reports" / report / "metrics.csv")
    lines = heading(report, command, table, ["planner", "success", "min separation (m)", "excess energy (kJ)",
                                             "∫‖a‖² dt per drone", "tracking (m)", "s per step",
                                             "bargaining iterations, mean"])
    for r in table:
        lines.append(f"| {NAMES.get(r['planner'], r['planner'])} | {verdict(r)} | {cell(number(r, 'min_separation_m'), '{:.2f}')} | "
                     f"{cell(number(r, 'excess_energy_kj'), '{:.2f}')} | {cell(number(r, 'accel_sq_per_drone'), '{:.1f}')} | "
                     f"{cell(number(r, 'tracking_error_m'))} | {cell(number(r, 'compute_time_per_step_s'))} | "
                     f"{cell(number(r, 'bargaining_iterations_mean'), '{:.2f}')} |")
    return lines + ["", *reading(table), ""]


def transition_table(report: str, command: str) -> list[str]:
    table = rows(ROOT / "reports" / report / "metrics.csv")
    lines = heading(report, command, table, ["planner", "success", "min separation (m)", "mission time (s)",
                                             "path per drone (m)", "tracking (m)", "compute per step / whole run (s)",
                                             "solver failures"])
    for r in table:
        steps, per_step = number(r, "steps"), number(r, "compute_time_per_step_s")
        total = per_step * steps if per_step is not None and steps else None
        lines.append(f"| {NAMES.get(r['planner'], r['planner'])} | {verdict(r)} | {cell(number(r, 'min_separation_m'))} | "
                     f"{cell(number(r, 'mission_time_s'), '{:.1f}')} | {cell(number(r, 'path_length_m'), '{:.2f}')} | "
                     f"{cell(number(r, 'tracking_error_m'))} | {cell(per_step)} / {cell(total, '{:.1f}')} | "
                     f"{r.get('solver_failures', '–')} |")
    return lines + ["", *reading(table), ""]


def reading(table: list[dict]) -> list[str]:
    """NBS-DMPC against the others of the same report, from the numbers: where it wins, ties and loses."""
    by = {r["planner"]: r for r in table}
    nbs = by.get("nbs")
    if nbs is None:
        return []
    out = []
    for other in ("decentral", "central", "qp-dmpc"):
        if other not in by:
            continue
        o, parts = by[other], []
        for key, what in (("excess_energy_kj", "excess energy"), ("accel_sq_per_drone", "∫‖a‖² dt"),
                          ("tracking_error_m", "tracking error"), ("path_length_m", "path length")):
            a, b = number(nbs, key), number(o, key)
            if a is not None and b:
                parts.append(f"{what} {100 * (a / b - 1):+.1f} %")
        a, b = number(nbs, "compute_time_per_step_s"), number(o, "compute_time_per_step_s")
        if a and b:
            parts.append(f"time per step {a / b:.2f}×")
        safe = [f"{NAMES[p]} {verdict(by[p])}" for p in ("nbs", other)]
        out.append(f"- NBS-DMPC against {NAMES[other]} (negative: NBS-DMPC lower): {', '.join(parts)}; success: "
                   f"{'; '.join(safe)}.")
    return out


def sweep_table() -> list[str]:
    table = rows(ROOT / "reports" / SWEEP / "sweep.csv")
    agents = sorted({int(r["n_agents"]) for r in table})
    planners = list(dict.fromkeys(r["planner"] for r in table))
    lines = [f"Safe and arrived over seeded trials (`reports/{SWEEP}/`; the trial count, compute and length are in "
             "its sweep.md):", "", "| planner | " + " | ".join(f"N = {n}" for n in agents) + " |",
             "|---|" + "---|" * len(agents)]
    for planner in planners:
        cells = []
        for n in agents:
            mine = [r for r in table if r["planner"] == planner and int(r["n_agents"]) == n]
            ok = np.mean([r["success"] == "true" for r in mine]) if mine else None
            unsafe = sum(r["safe"] != "true" for r in mine)
            cells.append("–" if ok is None else f"{100 * ok:.0f} % ({unsafe} unsafe of {len(mine)})")
        lines.append(f"| {NAMES.get(planner, planner)} | " + " | ".join(cells) + " |")
    return lines + [""]


def text() -> str:
    lines = ["# Results", "",
             "Generated by `python reports/make_results.py` from the committed reports (`tests/test_docs.py` checks",
             "it is current); each report's own `report.md` has the figures and what was run. Safety and success",
             "come from the continuous-time checker. Excess energy is the energy above hover for the same flight",
             "time, ∫‖a‖² dt the flown acceleration squared (the unicycle's includes V ω); times are wall times of",
             "the whole fleet per control step on this 2-core machine. Seed 003's Table 1 measured where drones",
             "negotiate, 10 seeds a cell, is `reports/table1/` (its headline is in the README).", "",
             "## Unicycle shows (the NBS-DMPC set-up)", ""]
    for report, command in SHOWS:
        lines += show_table(report, command)
    lines += ["## Double-integrator transitions (the QP DMPC set-up)", ""]
    for report, command in TRANSITIONS:
        lines += transition_table(report, command)
    lines += ["## Success rates", "", *sweep_table()]
    return "\n".join(lines)


if __name__ == "__main__":
    PAGE.write_text(text())
    print(f"wrote {PAGE}")
