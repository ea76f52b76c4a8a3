"""Separating planes between committed plans: the hard, recursively feasible collision constraints.

Every drone's committed plan is its previous plan shifted one step and ended at rest (`Plans.committed`);
all drones know each other's. In scaled coordinates q = Theta^-1 p (Theta = diag(1, 1, c), so that the
ellipsoidal distance is the Euclidean one) the relative motion of drones i and j over interval h,
[t_{h-1}, t_h], along the committed chords is r(s) = (1 - s) r(h-1) + s r(h). Let r* be its point closest
to the origin, n = r* / |r*| and m(h) = (q_i(h) + q_j(h)) / 2 the committed mid-points. Drone i keeps

    n . (q_i(h-1) - m(h-1)) >= b   and   n . (q_i(h) - m(h)) >= b,     b = min(d_safe / 2 + delta, |r*| / 2)

and drone j the same with -n (both compute the same plane from the same plans). Both ends of the
interval on its side put drone i's chord there; its true motion strays from the chord by at most
delta = accel_bound dt^2 / 8 (linear interpolation error), so over the whole interval
n . (q_i(t) - q_j(t)) >= 2 b - 2 delta: the drones are >= d_safe apart in continuous time when b is not
reduced. The committed plans satisfy their own planes (n . r(s) >= |r*| >= 2 b on a segment), so the
shifted previous plan is always feasible: recursive feasibility. b < d_safe / 2 + delta only when the
committed plans themselves came too close (wind, a dropped drone, a lost message: what the plans did not
foresee); the shortfall is reported as slack, never hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOLERANCE_M = 1e-6  # a flown plan may miss its planes by this much (solver round-off; the checker's own tolerance)


@dataclass(frozen=True)
class Planes:
    """The planes of P drone pairs (i, j) over H intervals, seen from drone i."""

    normal: np.ndarray  # (P, H, 3) unit normals in scaled coordinates, pointing from j to i
    mid: np.ndarray  # (P, H, 2) n . m at the interval's start and end sample
    half_gap: np.ndarray  # (P, H) |r*| / 2: the half-gap the committed plans keep

    def take(self, rows: slice | np.ndarray) -> "Planes":
        """The planes of the pairs `rows`."""
        return Planes(self.normal[rows], self.mid[rows], self.half_gap[rows])

    def lower(self, required: np.ndarray | float) -> np.ndarray:
        """(P, H, 2) right-hand sides n . m + b with b = min(required, |r*| / 2)."""
        b = np.minimum(np.asarray(required, float).reshape(-1, 1), self.half_gap)
        return self.mid + b[..., None]


def chord_deviation(accel_bound: float, dt: float, downwash: float) -> float:
    """delta: how far the motion between two samples strays from their chord, in scaled coordinates."""
    return accel_bound * dt**2 / 8.0 * max(1.0, 1.0 / downwash)


def scaling(downwash: float) -> np.ndarray:
    """Theta^-1 as a vector: positions times this are the scaled coordinates q."""
    return np.array([1.0, 1.0, 1.0 / downwash])


def planes(own: np.ndarray, others: np.ndarray, scale: np.ndarray, ahead: np.ndarray | None = None) -> Planes:
    """The planes between drone i's committed positions `own` (H+1, 3) or (P, H+1, 3) and those of the
    others (P, H+1, 3) (module docstring). Where the chord passes through the origin (|r*| = 0: the
    committed plans meet) the normal is horizontal and across the chord, so n . r = 0 = 2 b on it and the
    committed plans still satisfy their planes; `ahead` (P,) bool breaks the last tie (a chord that is a
    point or vertical): True where i has the lower index (n = +x), so the drones pick opposite sides."""
    q_i = np.broadcast_to(own * scale, others.shape)
    q_j = others * scale
    normal, dist = _nearest(q_i - q_j, ahead)
    m = (q_i + q_j) / 2.0
    return Planes(normal, _at_ends(normal, m), dist / 2.0)


def obstacle_planes(own: np.ndarray, tracks: np.ndarray, metric: np.ndarray) -> Planes:
    """The planes between committed positions `own` (P, H+1, 3) and obstacle centres `tracks` (P, H+1, 3)
    in the obstacles' metric (P, 1, 3): (1, 1, 1) for a sphere, (1, 1, 0) for a vertical cylinder
    (horizontal distance). The obstacle keeps no part of the gap: `half_gap` is the whole |r*|, and the
    drone keeps n . metric (p - c) >= min(R + delta, |r*|) at both ends of every interval."""
    normal, dist = _nearest(metric * (own - tracks), np.ones(len(own), bool))
    return Planes(normal, _at_ends(normal, metric * tracks), dist)


def _nearest(r: np.ndarray, ahead: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(P, H, 3) unit normals toward the point r* of each chord [r(h-1), r(h)] of r (P, H+1, 3) closest to
    the origin, and (P, H) |r*| (the degenerate cases of `planes`)."""
    r0, r1 = r[:, :-1], r[:, 1:]
    step = r1 - r0
    step2 = np.einsum("phk,phk->ph", step, step)
    s = np.clip(np.divide(-np.einsum("phk,phk->ph", r0, step), step2, out=np.zeros_like(step2),
                          where=step2 > 1e-18), 0.0, 1.0)
    closest = r0 + s[..., None] * step
    dist = np.linalg.norm(closest, axis=2)
    normal = np.divide(closest, dist[..., None], out=np.zeros_like(closest), where=dist[..., None] > 1e-9)
    degenerate = dist <= 1e-9
    if degenerate.any():  # the chord passes through the origin: a normal across it keeps n . r(s) = 0 = |r*|
        across = np.stack([step[..., 1], -step[..., 0], np.zeros_like(step2)], axis=-1)
        size = np.linalg.norm(across, axis=-1, keepdims=True)
        fallback = np.zeros_like(closest)
        fallback[..., 0] = 1.0 if ahead is None else np.where(ahead, 1.0, -1.0)[:, None]
        across = np.where(size > 1e-9, across / np.maximum(size, 1e-300), fallback)
        normal[degenerate] = across[degenerate]
    return normal, dist


def _at_ends(normal: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P, H, 2) n(h) . points at the start and the end sample of every interval h."""
    return np.stack([np.einsum("phk,phk->ph", normal, points[:, :-1]),
                     np.einsum("phk,phk->ph", normal, points[:, 1:])], axis=2)


def clearance(normal: np.ndarray, positions: np.ndarray, lower: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(P,) the smallest n . q - lower of plans `positions` (H+1, 3) or (P, H+1, 3) over the plane rows
    (normals (P, H, 3)) the local problem holds: the end of every interval and the start of every interval
    but the first (a constant)."""
    q = np.broadcast_to(positions * scale, normal.shape[:1] + positions.shape[-2:])
    end = np.einsum("phk,phk->ph", normal, q[:, 1:]) - lower[..., 1]
    start = np.einsum("phk,phk->ph", normal[:, 1:], q[:, 1:-1]) - lower[:, 1:, 0]
    return np.minimum(end.min(axis=1), start.min(axis=1) if start.size else np.inf)


def near_pairs(tree, points: np.ndarray, radius: np.ndarray, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (r, j): the drones j of the cKDTree `tree` within radius[r] of points[r], other than agents[r]."""
    near = tree.query_ball_point(points, radius)
    rows = np.repeat(np.arange(len(agents)), [len(ids) for ids in near])
    others = np.concatenate([np.asarray(ids, int) for ids in near] + [np.zeros(0, int)])
    keep = others != agents[rows]
    return rows[keep], others[keep]
