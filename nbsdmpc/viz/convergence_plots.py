"""Figures of the convergence study (matplotlib, Agg backend, PNG); inputs are the study's CSV rows."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nbsdmpc.viz.plots import _save  # noqa: E402


def iterations_histogram(by_n: dict[int, list[dict]], path: Path) -> Path:
    """Iterations to converge per control step, per N: all steps and the steps with a conflict."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    top = max(r["iterations"] for rows in by_n.values() for r in rows)
    bins = np.arange(0.5, top + 1.5)
    for ax, title, keep in ((axes[0], "all steps", lambda r: True), (axes[1], "steps with a conflict",
                                                                       lambda r: r["conflict"])):
        for n, rows in by_n.items():
            its = [r["iterations"] for r in rows if keep(r)]
            if its:
                ax.hist(its, bins=bins, histtype="step", lw=1.5, label=f"N = {n} ({len(its)} steps)")
        ax.axvspan(5, 10, color="0.85", zorder=0, label="seed 003: 5-10 (N = 100)")
        ax.set_xlabel("iterations p until converged")
        ax.set_ylabel("control steps")
        ax.set_title(title)
        ax.legend(fontsize=7)
    return _save(fig, path)


def iterations_vs_n(summaries: list[dict], path: Path) -> Path:
    """Mean and max iterations per step against N, all steps and conflict steps."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    n = [s["n_agents"] for s in summaries]
    ax.plot(n, [s["iterations_mean"] for s in summaries], "o-", label="mean, all steps")
    ax.plot(n, [s["iterations_mean_conflict"] for s in summaries], "s-", label="mean, conflict steps")
    ax.plot(n, [s["iterations_max"] for s in summaries], "^--", label="max")
    ax.axhspan(5, 10, color="0.85", zorder=0, label="seed 003: 5-10 at N = 100")
    ax.set_xlabel("drones N")
    ax.set_ylabel("iterations per control step")
    ax.legend(fontsize=7)
    return _save(fig, path)


def per_iteration(rows: list[dict], key: str, ylabel: str, path: Path, relative: bool = False) -> Path:
    """One line per sampled step (one panel per configuration) of `key` against the iteration p."""
    configs = list(dict.fromkeys(r["config"] for r in rows))
    fig, axes = plt.subplots(1, len(configs), figsize=(4.2 * len(configs), 3.6), squeeze=False)
    for ax, config in zip(axes[0], configs):
        mine = [r for r in rows if r["config"] == config]
        for k in dict.fromkeys(r["step"] for r in mine):
            series = [r for r in mine if r["step"] == k]
            y = np.array([r[key] for r in series], float)
            if relative:
                y = y / y[0] if y[0] != 0 else y
            ax.plot([r["iteration"] for r in series], y, "o-", ms=3, label=f"step {k}")
        ax.set_title(config.split("_sigma")[0] if "_sigma" in config else config, fontsize=9)
        ax.set_xlabel("iteration p")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=6)
    return _save(fig, path)


def sigma_trajectories(rows: list[dict], path: Path) -> Path:
    """sigma_i^p of the bargaining players of the sampled steps, one panel per configuration."""
    configs = list(dict.fromkeys(r["config"] for r in rows))
    fig, axes = plt.subplots(1, len(configs), figsize=(4.2 * len(configs), 3.6), squeeze=False)
    for ax, config in zip(axes[0], configs):
        mine = [r for r in rows if r["config"] == config]
        for key in dict.fromkeys((r["step"], r["agent"]) for r in mine):
            series = [r for r in mine if (r["step"], r["agent"]) == key]
            ax.plot([r["iteration"] for r in series], [r["sigma"] for r in series], lw=0.8)
        ax.set_yscale("log")
        ax.set_title(config.split("_sigma")[0] if "_sigma" in config else config, fontsize=9)
        ax.set_xlabel("iteration p")
        ax.set_ylabel("σ_i^p")
    return _save(fig, path)


def sensitivity(summaries: list[dict], path: Path) -> Path:
    """Mean iterations (conflict steps) and compute time per step of every sensitivity configuration."""
    labels = [s["setting"] for s in summaries]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(labels))
    axes[0].bar(x, [s["iterations_mean_conflict"] for s in summaries])
    axes[0].set_ylabel("mean iterations, conflict steps")
    axes[1].bar(x, [s["compute_time_per_step_s"] for s in summaries], color="tab:orange")
    axes[1].set_ylabel("compute time per step (s)")
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=7)
    return _save(fig, path)
