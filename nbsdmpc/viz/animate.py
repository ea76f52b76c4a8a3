"""`nbsdmpc animate`: an animation of a run directory, a flat view and a 3-D view, drones as lit points.

The flat view is chosen from the show (`flat_view`): the top view (x-y) for a show spread horizontally,
the front view (x-z, as the audience sees it) for one drawn in a vertical plane (text, a logo).

Drones closer than d_safe to another drone at a shown sample (ellipsoidal, as the checker measures)
are drawn red, closer than NEAR_MISS * d_safe orange; the continuous-time minimum between samples is
the checker's business (`nbsdmpc check`). Long runs are subsampled to at most `max_frames` frames.
GIF by Pillow (matplotlib's PillowWriter); MP4 only where ffmpeg is installed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from nbsdmpc.check import safety  # noqa: E402
from nbsdmpc.errors import InputError  # noqa: E402
from nbsdmpc.io.files import atomic_path  # noqa: E402
from nbsdmpc.io.trajectory import read_csv  # noqa: E402

NEAR_MISS = 1.5  # x d_safe: drawn orange
MAX_FRAMES = 120
FPS = 15
MAX_TRAILS = 300  # draw every drone's faint path only up to this many drones (speed)
LIT, NEAR, HIT = "#fff3c4", "#ff9f1c", "#ff3b30"
SUFFIXES = (".gif", ".mp4")


@dataclass(frozen=True)
class AnimationResult:
    path: Path
    frames: int
    seconds: float  # wall time to render and write
    near_miss_frames: int  # shown frames with a drone closer than NEAR_MISS * d_safe
    collision_frames: int  # shown frames with a drone closer than d_safe
    view: str  # the flat view drawn: "top" or "front"


def flat_view(positions: np.ndarray) -> tuple[str, tuple[int, int]]:
    """("front", (x, z)) when the drones spread more vertically than across (y) over the run, else
    ("top", (x, y))."""
    extent = np.ptp(np.asarray(positions).reshape(-1, 3), axis=0)
    return ("front", (0, 2)) if extent[2] > extent[1] else ("top", (0, 1))


def frame_indices(n_samples: int, max_frames: int) -> np.ndarray:
    """At most max_frames sample indices, evenly spaced, first and last included."""
    count = min(n_samples, max(2, max_frames))
    return np.unique(np.round(np.linspace(0, n_samples - 1, count)).astype(int))


def nearest_distances(positions: np.ndarray, downwash: float) -> np.ndarray:
    """(N,) ellipsoidal distance from each drone to its nearest other drone (inf when alone)."""
    if len(positions) < 2:
        return np.full(len(positions), np.inf)
    scaled = positions / np.array([1.0, 1.0, downwash])
    return cKDTree(scaled).query(scaled, k=2)[0][:, 1]


def animate(run_dir: str | Path, out: str | Path | None = None, *, max_frames: int = MAX_FRAMES,
            fps: int = FPS) -> AnimationResult:
    """Render run_dir's trajectory to `out` (default run_dir/show.gif); .gif or .mp4."""
    run_dir = Path(run_dir)
    if not (run_dir / "run.json").is_file() or not (run_dir / "trajectory.csv").is_file():
        raise InputError(f"{run_dir}: not a run directory; expected run.json and trajectory.csv in it")
    out = Path(out) if out is not None else run_dir / "show.gif"
    if out.is_dir():
        raise InputError(f"--out: {out} is a directory; expected a file name ending in .gif or .mp4")
    writer = _writer(out, fps)
    if max_frames < 2:
        raise InputError(f"--max-frames: expected an integer >= 2, got {max_frames}")
    started = time.perf_counter()
    spec, _ = safety.read_run_spec(run_dir / "run.json")
    traj = read_csv(run_dir / "trajectory.csv")
    frames = frame_indices(len(traj.t), max_frames)
    view, axes = flat_view(traj.positions)
    fig, update = _figure(traj, spec, frames, run_dir.name, axes)
    out.parent.mkdir(parents=True, exist_ok=True)
    flags = []
    try:
        with atomic_path(out) as tmp, writer.saving(fig, str(tmp), dpi=fig.dpi):
            for k in frames:  # one draw per frame (FuncAnimation would draw each twice)
                flags.append(update(int(k)))
                writer.grab_frame()
    finally:
        plt.close(fig)
    return AnimationResult(path=out, frames=len(frames), seconds=time.perf_counter() - started,
                           near_miss_frames=sum(n for n, _ in flags), collision_frames=sum(h for _, h in flags),
                           view=view)


def _writer(out: Path, fps: int):
    """PillowWriter for .gif, FFMpegWriter for .mp4 if ffmpeg exists; InputError otherwise."""
    if out.suffix.lower() not in SUFFIXES:
        raise InputError(f"--out: {out} has suffix {out.suffix or '(none)'!r}; expected .gif or .mp4")
    if out.suffix.lower() == ".gif":
        return animation.PillowWriter(fps=fps)
    if not animation.FFMpegWriter.isAvailable():
        raise InputError(f"--out: {out}: writing .mp4 needs ffmpeg on the PATH, which is not installed here; "
                         f"expected a .gif name instead")
    return animation.FFMpegWriter(fps=fps, bitrate=2400)


def _figure(traj, spec: safety.CheckSpec, frames: np.ndarray, title: str, axes: tuple[int, int] = (0, 1)):
    """The flat view on `axes` (indices of x, y, z), the 3-D view and a function that draws sample k (returns
    near-miss and collision flags)."""
    pos = traj.positions
    a, b = axes
    lo, hi = np.array(spec.workspace_min), np.array(spec.workspace_max)
    lo, hi = _view_box(pos, lo, hi)
    plt.style.use("dark_background")
    fig = plt.figure(figsize=(10, 5), dpi=72)
    top = fig.add_subplot(1, 2, 1)
    view = fig.add_subplot(1, 2, 2, projection="3d")
    plt.style.use("default")
    top.set_xlim(lo[a], hi[a])
    top.set_ylim(lo[b], hi[b])
    top.set_aspect("equal")
    top.set_xlabel(f"{'xyz'[a]} (m)", fontsize=10)
    top.set_ylabel(f"{'xyz'[b]} (m)", fontsize=10)
    top.set_title("top view" if b == 1 else "front view (from -y)", fontsize=10, color="white")
    zlo, zhi = _vertical_room(lo, hi)
    view.set_xlim(lo[0], hi[0])
    view.set_ylim(lo[1], hi[1])
    view.set_zlim(zlo, zhi)
    view.set_box_aspect(np.maximum([hi[0] - lo[0], hi[1] - lo[1], zhi - zlo], 1e-6))
    view.view_init(elev=15, azim=-75)  # from the audience side (-y), a little from above
    view.set_title("3-D view", fontsize=10, color="white")
    view.set_xlabel("x (m)", labelpad=2)
    view.set_ylabel("y (m)", labelpad=2)
    view.set_zlabel("z (m)", labelpad=2)
    view.tick_params(labelsize=8, pad=0)
    for axis in (view.xaxis, view.yaxis, view.zaxis):
        axis.pane.set_facecolor((0.05, 0.05, 0.1, 1.0))
        axis.set_major_locator(MaxNLocator(3))  # tick labels are most of the drawing time
    for axis in (top.xaxis, top.yaxis):
        axis.set_major_locator(MaxNLocator(5))
    if traj.n_agents <= MAX_TRAILS:
        for i in range(traj.n_agents):
            top.plot(pos[:, i, a], pos[:, i, b], color="#6a7bff", lw=0.5, alpha=0.25)
            view.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color="#6a7bff", lw=0.4, alpha=0.2)
    size = max(4.0, 40.0 / np.sqrt(traj.n_agents))
    glow = top.scatter(pos[0, :, a], pos[0, :, b], s=size * 6, c=LIT, alpha=0.25, linewidths=0)
    dots = top.scatter(pos[0, :, a], pos[0, :, b], s=size, c=LIT, linewidths=0)
    glow3 = view.scatter(pos[0, :, 0], pos[0, :, 1], pos[0, :, 2], s=size * 6, c=LIT, alpha=0.25,
                         linewidths=0, depthshade=False)
    dots3 = view.scatter(pos[0, :, 0], pos[0, :, 1], pos[0, :, 2], s=size, c=LIT, linewidths=0, depthshade=False)
    heading = fig.suptitle("", fontsize=10, color="white")
    fig.text(0.01, 0.01, f"orange: closer than {NEAR_MISS:g} d_safe, red: closer than d_safe = {spec.d_safe:g} m "
             f"(at the shown samples)", fontsize=9, color="#bbbbbb")

    def update(k: int) -> tuple[bool, bool]:
        p = pos[k]
        dist = nearest_distances(p, spec.downwash)
        colors = np.where(dist < spec.d_safe, HIT, np.where(dist < NEAR_MISS * spec.d_safe, NEAR, LIT))
        for artist in (glow, dots):
            artist.set_offsets(p[:, [a, b]])
            artist.set_color(colors)
        for artist in (glow3, dots3):
            artist._offsets3d = (p[:, 0], p[:, 1], p[:, 2])
            artist.set_color(colors)
        heading.set_text(f"{title}   t = {traj.t[k]:5.1f} s   nearest pair {dist.min():.2f} m")
        return bool(np.any(dist < NEAR_MISS * spec.d_safe)), bool(np.any(dist < spec.d_safe))

    fig.subplots_adjust(left=0.07, right=0.97, bottom=0.15, top=0.9, wspace=0.15)
    return fig, update


def _vertical_room(lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """The 3-D view's z range: the view box's, widened about its middle to a fifth of its widest horizontal
    side, so a flat show is a sheet in a box and not a line of overlapping tick labels."""
    half = max(hi[2] - lo[2], 0.2 * max(hi[0] - lo[0], hi[1] - lo[1])) / 2
    middle = (lo[2] + hi[2]) / 2
    return middle - half, middle + half


def _view_box(pos: np.ndarray, ws_lo: np.ndarray, ws_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The drones' bounding box with a 10 % margin, inside the workspace where that is finite."""
    lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
    pad = 0.1 * np.maximum(hi - lo, 1.0)
    lo, hi = lo - pad, hi + pad
    return np.maximum(lo, np.where(np.isfinite(ws_lo), ws_lo, lo)), np.minimum(hi, np.where(np.isfinite(ws_hi), ws_hi, hi))
