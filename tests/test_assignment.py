"""Tests for nbsdmpc.problem.assignment: optimality of Hungarian, fixed points of swap, errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from nbsdmpc.errors import InputError
from nbsdmpc.problem.assignment import METHODS, _check_shapes, assign, swap, swap_fixed_point, total_distance


def cost(starts: np.ndarray, targets: np.ndarray, perm) -> float:
    """Sum of squared start-to-target distances under perm."""
    return float(np.sum((starts - targets[np.asarray(perm)]) ** 2))


def instance(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random starts and targets in a 100 m cube."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 100, (n, 3)), rng.uniform(0, 100, (n, 3))


def is_permutation(perm: np.ndarray, n: int) -> bool:
    """True if perm is an integer array holding each of 0..n-1 once."""
    return np.issubdtype(perm.dtype, np.integer) and sorted(perm.tolist()) == list(range(n))


@pytest.mark.parametrize("seed", range(40))
def test_hungarian_matches_brute_force(seed: int) -> None:
    n = 1 + seed % 7
    starts, targets = instance(seed, n)
    perm = assign("hungarian", starts, targets)
    best = min(cost(starts, targets, p) for p in itertools.permutations(range(n)))
    assert is_permutation(perm, n)
    assert cost(starts, targets, perm) == pytest.approx(best, rel=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_swap_reaches_a_fixed_point(seed: int) -> None:
    n = 2 + 3 * seed  # 2 .. 59
    starts, targets = instance(100 + seed, n)
    perm = assign("swap", starts, targets)
    assert is_permutation(perm, n)
    assert swap_fixed_point(starts, targets, perm)
    assert cost(starts, targets, perm) <= cost(starts, targets, np.arange(n)) + 1e-9


def test_swap_uncrosses_two_agents() -> None:
    starts = np.array([[0.0, 0.0, 10.0], [10.0, 0.0, 10.0]])
    targets = np.array([[10.0, 5.0, 10.0], [0.0, 5.0, 10.0]])
    assert not swap_fixed_point(starts, targets, np.arange(2))
    assert assign("swap", starts, targets).tolist() == [1, 0]


def test_fixed_is_identity() -> None:
    starts, targets = instance(7, 9)
    assert assign("fixed", starts, targets).tolist() == list(range(9))


def test_every_method_returns_a_permutation() -> None:
    starts, targets = instance(8, 25)
    for method in METHODS:
        assert is_permutation(assign(method, starts, targets), 25)


def test_total_distance() -> None:
    starts = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 5.0]])
    targets = np.array([[4.0, 5.0, 0.0], [0.0, 0.0, 2.0]])
    assert total_distance(starts, targets, np.array([0, 1])) == pytest.approx(8.0)
    assert total_distance(starts, targets, np.array([1, 0])) == pytest.approx(
        np.sqrt(1 + 1 + 4) + np.sqrt(16 + 25 + 25))


def test_swap_sweeps_until_no_pair_crosses() -> None:
    """On this instance one sweep leaves crossing pairs (found by search): the sweeps go on until none is
    left; `max_sweeps` caps them (0: the identity)."""
    rng = np.random.default_rng(78)
    starts, targets = rng.uniform(-10, 10, (9, 2)), rng.uniform(-10, 10, (9, 2))
    assert not swap_fixed_point(starts, targets, swap(starts, targets, max_sweeps=1))
    assert swap_fixed_point(starts, targets, swap(starts, targets))
    assert swap(starts, targets, max_sweeps=0).tolist() == list(range(9))


def test_unknown_method() -> None:
    starts, targets = instance(1, 3)
    with pytest.raises(InputError) as info:
        assign("hungarain", starts, targets)
    message = str(info.value)
    assert message.startswith('method: unknown assignment "hungarain" (did you mean "hungarian"?); ')
    assert message.endswith("expected one of hungarian, swap, fixed")
    with pytest.raises(InputError) as info:
        assign(3, starts, targets)
    assert str(info.value) == "method: unknown assignment 3; expected one of hungarian, swap, fixed"


def test_shape_mismatch() -> None:
    with pytest.raises(ValueError, match=r"must both be \(N, d\) arrays of one shape, got \(3, 3\) and \(4, 3\)"):
        assign("hungarian", np.zeros((3, 3)), np.zeros((4, 3)))


def test_swap_keeps_sweeping_until_no_pair_crosses():
    """In this 4-drone instance (seed 818) the first sweep's swaps make a new crossing pair (checked by hand with
    one sweep): only a second sweep reaches the fixed point."""
    rng = np.random.default_rng(818)
    starts, targets = rng.uniform(0, 10, (4, 2)), rng.uniform(0, 10, (4, 2))
    perm = swap(starts, targets)
    assert sorted(perm.tolist()) == [0, 1, 2, 3] and swap_fixed_point(starts, targets, perm)


def test_shapes_are_checked_and_returned_as_floats():
    s, g = _check_shapes([[1, 2]], [[3, 4]])
    assert s.dtype == float and g.dtype == float
