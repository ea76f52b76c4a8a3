"""Target assignment: which formation slot each agent flies to."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from nbsdmpc.errors import InputError, did_you_mean

METHODS = ("hungarian", "swap", "fixed")


def _check_shapes(starts: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return starts and targets as float arrays, raising ValueError unless both are (N, d)."""
    s, g = np.asarray(starts, dtype=float), np.asarray(targets, dtype=float)
    if s.ndim != 2 or s.shape != g.shape:
        raise ValueError(f"starts and targets must both be (N, d) arrays of one shape, got {s.shape} and {g.shape}")
    return s, g


def hungarian(starts: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Minimise the sum of squared distances (optimal, and free of crossings for straight-line motion)."""
    _, cols = linear_sum_assignment(cdist(starts, targets, "sqeuclidean"))
    return cols.astype(int)


def _pair_dots(starts: np.ndarray, goals: np.ndarray, i: int) -> np.ndarray:
    """u_ij . w_ij for agent i against every j, with u = start_j - start_i and w = goal_j - goal_i."""
    return np.einsum("jk,jk->j", starts - starts[i], goals - goals[i])


def swap(starts: np.ndarray, targets: np.ndarray, max_sweeps: int | None = None) -> np.ndarray:
    """Pairwise swap heuristic: from the identity, swap targets of pairs with u.w < 0 until none is left.

    Each swap of a pair (i, j) with u.w < 0 lowers the total sum of squared start-to-target distances by
    exactly 2|u.w| (and lowers that pair's own term |u - w|^2 of the pairwise sum), so in exact arithmetic
    the sweeps cannot cycle and end at a fixed point. Rounding in near-tie dot products could still make
    them revisit a permutation, so at most `max_sweeps` (default 10 N) sweeps are run; if the cap is hit
    the current permutation is returned as is (still a permutation, maybe not a fixed point).
    """
    n = len(starts)
    perm = np.arange(n)
    goals = targets.copy()  # goals[i] = targets[perm[i]], kept in step with perm
    for _ in range(10 * n if max_sweeps is None else max_sweeps):
        swapped = False
        for i in range(n):
            while True:
                dots = _pair_dots(starts, goals, i)
                j = int(np.argmin(dots))  # the most crossing partner: the largest decrease
                if dots[j] >= 0:
                    break
                perm[[i, j]] = perm[[j, i]]
                goals[[i, j]] = goals[[j, i]]
                swapped = True
        if not swapped:
            break
    return perm


def swap_fixed_point(starts: np.ndarray, targets: np.ndarray, perm: np.ndarray) -> bool:
    """True if no agent pair has u.w < 0 under perm, i.e. the swap heuristic would change nothing."""
    s, g = _check_shapes(starts, targets)
    goals = g[np.asarray(perm)]
    return all(_pair_dots(s, goals, i).min() >= 0 for i in range(len(s)))


def assign(method: str, starts: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """perm with perm[i] = index of the target slot given to agent i, by the named method."""
    if method not in METHODS:
        hint = did_you_mean(method, METHODS) if isinstance(method, str) else ""
        shown = f'"{method}"' if isinstance(method, str) else repr(method)
        raise InputError(f"method: unknown assignment {shown}{hint}; expected one of {', '.join(METHODS)}")
    s, g = _check_shapes(starts, targets)
    if method == "hungarian":
        return hungarian(s, g)
    if method == "swap":
        return swap(s, g)
    return np.arange(len(s))


def total_distance(starts: np.ndarray, targets: np.ndarray, perm: np.ndarray) -> float:
    """Sum of straight-line start-to-target distances under perm (for reports)."""
    s, g = _check_shapes(starts, targets)
    return float(np.linalg.norm(s - g[np.asarray(perm)], axis=1).sum())
