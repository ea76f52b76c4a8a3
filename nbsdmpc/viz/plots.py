"""Figures of comparison reports (matplotlib, Agg backend, PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from nbsdmpc.check.metrics import energy_per_drone_j, tracking_errors  # noqa: E402
from nbsdmpc.sim.closed_loop import Result  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories(results: dict[str, Result], path: Path) -> Path:
    """Top view of every drone's path per planner, starts (o) and final slots (x)."""
    fig, axes = plt.subplots(1, len(results), figsize=(4.5 * len(results), 4.5), squeeze=False)
    for ax, (name, r) in zip(axes[0], results.items()):
        for i in range(r.positions.shape[1]):
            ax.plot(r.positions[:, i, 0], r.positions[:, i, 1], lw=0.7)
        ax.plot(r.positions[0, :, 0], r.positions[0, :, 1], "o", ms=3, color="k", label="start")
        ax.plot(r.references[-1, :, 0], r.references[-1, :, 1], "x", ms=4, color="r", label="final slot")
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    axes[0][0].legend(loc="best", fontsize=7)
    return _save(fig, path)


def min_distances(r: Result) -> np.ndarray:
    """(K+1,) smallest ellipsoidal distance between any two drones at each sample."""
    scale = np.array([1.0, 1.0, 1.0 / r.scenario.downwash])
    if r.positions.shape[1] < 2:
        return np.full(len(r.t), np.inf)
    out = np.empty(len(r.t))
    for k, p in enumerate(r.positions):
        dist, _ = cKDTree(p * scale).query(p * scale, k=2)
        out[k] = dist[:, 1].min()
    return out


def separation(results: dict[str, Result], d_safe: float, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, r in results.items():
        ax.plot(r.t, min_distances(r), label=name, lw=1)
    ax.axhline(d_safe, color="r", ls="--", lw=1, label="d_safe")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("min distance (m, at samples)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    return _save(fig, path)


def tracking(results: dict[str, Result], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, r in results.items():
        e = tracking_errors(r)
        line, = ax.plot(r.t, e.mean(axis=1), label=f"{name} mean", lw=1)
        ax.plot(r.t, e.max(axis=1), color=line.get_color(), lw=0.6, ls=":", label=f"{name} max")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tracking error (m)")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def energy(results: dict[str, Result], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, r in results.items():
        e = np.sort(energy_per_drone_j(r) / 1e3)
        ax.plot(np.arange(len(e)), e, label=name, lw=1.2)
    ax.set_xlabel("drone (sorted)")
    ax.set_ylabel("energy per drone (kJ)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def iterations(results: dict[str, Result], path: Path) -> Path | None:
    """Bargaining iterations per control step of the planners that bargain."""
    bargaining = {n: r for n, r in results.items() if any(i.log is not None for i in r.infos)}
    if not bargaining:
        return None
    fig, ax = plt.subplots(figsize=(7, 3.0))
    for name, r in bargaining.items():
        ax.plot(r.t[:-1], [i.iterations for i in r.infos], lw=0.8, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("bargaining iterations")
    ax.legend(fontsize=8)
    return _save(fig, path)
