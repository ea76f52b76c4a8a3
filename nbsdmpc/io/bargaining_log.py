"""bargaining.csv (DESIGN 4.2): the log of a planner that bargains, one row per step, iteration and drone, and
the convergence figures metrics.json takes from it. Written by the run directory for any planner whose
StepInfo carries a log, so generic code needs no planner."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbsdmpc.io.files import atomic_write_text

COLUMNS = ("step", "iteration", "agent", "J", "Jhat", "P", "sigma", "d", "gain", "G", "nash_log_product")
IR_TOL = 1e-9  # relative: Jhat_i > d_i (1 + IR_TOL) is a loss (summarize counts with the same)


def write_csv(path: Path, rows: np.ndarray) -> None:
    """Write the rows (of COLUMNS): step, iteration, agent as integers, then the costs and factors."""
    ints = rows[:, :3].astype(np.int64)
    body = "\n".join(
        f"{a},{b},{c}," + ",".join(f"{v:.10g}" for v in rest) for (a, b, c), rest in zip(ints, rows[:, 3:]))
    atomic_write_text(path, ",".join(COLUMNS) + "\n" + body + "\n")


def summarize(log: np.ndarray, rel_tol: float = IR_TOL) -> dict:
    """Convergence figures of a bargaining log (rows of COLUMNS) for metrics and reports.

    - iterations per step (mean, max);
    - share of steps in which G = sum_i Jhat_i is non-increasing over the iterations 0..last (up to a
      relative rounding tolerance; seed 003 claims monotone decrease);
    - share of drone-steps whose final Jhat_i <= d_i (individual rationality of the outcome).
    """
    step, iteration, agent = log[:, 0], log[:, 1], log[:, 2]
    first_agent = agent == 0
    steps = np.unique(step)
    g_by_step = {k: log[first_agent & (step == k)] for k in steps}
    iterations, monotone = [], []
    for k, rows in g_by_step.items():
        rows = rows[np.argsort(rows[:, 1])]
        g = rows[:, COLUMNS.index("G")]
        iterations.append(int(rows[-1, 1]))
        monotone.append(bool(np.all(np.diff(g) <= rel_tol * np.maximum(1.0, np.abs(g[:-1])))))
    order = np.lexsort((iteration, agent, step))  # the last iteration's row of every (step, agent)
    keys = log[order][:, [0, 2]]
    is_last = np.append(np.any(keys[1:] != keys[:-1], axis=1), True)
    final = log[order][is_last]
    jhat, d = final[:, COLUMNS.index("Jhat")], final[:, COLUMNS.index("d")]
    rational = jhat <= d + rel_tol * np.maximum(1.0, np.abs(d))
    return {
        "bargaining_iterations_mean": float(np.mean(iterations)),
        "bargaining_iterations_max": int(np.max(iterations)),
        "g_monotone_share": float(np.mean(monotone)),
        "individual_rationality_share": float(np.mean(rational)),
    }
