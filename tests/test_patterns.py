"""Tests for nbsdmpc.patterns: slot counts, spacing, transforms and the InputError messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nbsdmpc.errors import InputError
from nbsdmpc.patterns import PATTERNS, formation_radius, min_spacing, resample_polyline, slots

CENTER = (0.0, 0.0, 20.0)
D_SAFE = 1.0


def make(pattern: str, n: int, params: dict | None = None, seed: int = 0, d_safe: float = D_SAFE) -> np.ndarray:
    """Call slots() in a 400 x 400 x 100 m workspace centred on the origin."""
    return slots(pattern, n, params or {}, rng=np.random.default_rng(seed), center=CENTER,
                 workspace_min=(-200.0, -200.0, 0.0), workspace_max=(200.0, 200.0, 100.0), d_safe=d_safe)


def sized(pattern: str, n: int) -> dict:
    """Parameters large enough that n slots sit at least D_SAFE apart."""
    if pattern == "points":
        return {"positions": [[3.0 * i, 0.0, 10.0] for i in range(n)]}
    if pattern in ("circle", "ring", "star", "spiral", "heart"):
        return {"radius": 150.0}
    if pattern == "line":
        return {"length": 300.0}
    return {}


def expect_error(key: str, pattern: str, n: int, params: dict, **kw) -> str:
    """Assert slots() raises InputError whose one-line message starts with 'key: '."""
    with pytest.raises(InputError) as info:
        make(pattern, n, params, **kw)
    message = str(info.value)
    assert message.startswith(f"{key}: "), message
    assert "\n" not in message
    return message


@pytest.mark.parametrize("pattern", sorted(PATTERNS))
@pytest.mark.parametrize("n", [1, 7, 100])
def test_exact_count_finite_and_spaced(pattern: str, n: int) -> None:
    out = make(pattern, n, sized(pattern, n))
    assert out.shape == (n, 3)
    assert np.all(np.isfinite(out))
    assert min_spacing(out) >= D_SAFE


@pytest.mark.parametrize("pattern", ["circle", "ring", "star", "spiral", "heart"])
def test_curve_patterns_fit_the_radius(pattern: str) -> None:
    out = make(pattern, 50)
    assert formation_radius(out, CENTER) <= 50.0 * math.sqrt(2) + 1e-9
    assert np.allclose(out[:, 2], CENTER[2])


def test_circle_is_on_the_radius() -> None:
    out = make("circle", 12, {"radius": 30.0, "center": [5.0, -5.0]})
    assert np.allclose(np.hypot(out[:, 0] - 5.0, out[:, 1] + 5.0), 30.0)


def test_ring_lies_in_the_annulus() -> None:
    out = make("ring", 200, {"radius": 60.0, "width": 20.0})
    r = np.hypot(out[:, 0], out[:, 1])
    assert r.min() >= 40.0 - 1e-9 and r.max() <= 60.0 + 1e-9
    assert len(np.unique(np.round(r, 6))) > 1  # several circles, not one


def test_star_has_a_tip_on_plus_y() -> None:
    out = make("star", 10, {"radius": 40.0, "points": 5})
    assert np.any(np.allclose(p[:2], [0.0, 40.0]) for p in out)


def test_grid_spacing_and_centring() -> None:
    out = make("grid", 9, {"spacing": 4.0})
    assert np.allclose(np.sort(np.unique(out[:, 0])), [-4.0, 0.0, 4.0])
    assert np.allclose(out[:, :2].mean(axis=0), 0.0)
    assert len(np.unique(make("grid", 9, {"columns": 9})[:, 1])) == 1


def test_resample_closed_circle_is_evenly_spaced() -> None:
    t = np.sort(np.random.default_rng(3).uniform(0, 2 * np.pi, 5000))  # uneven input vertices
    circle = np.column_stack([np.cos(t), np.sin(t)])
    out = resample_polyline(circle, 40, closed=True)
    gaps = np.linalg.norm(np.diff(np.vstack([out, out[:1]]), axis=0), axis=1)
    assert len(out) == 40
    assert gaps.max() / gaps.min() < 1.01


def test_resample_open_polyline_hits_the_ends() -> None:
    out = resample_polyline(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]), 5, closed=False)
    assert np.allclose(out[0], [0, 0]) and np.allclose(out[-1], [1, 3])
    assert np.allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 1.0)


def test_plane_xz_is_vertical() -> None:
    out = make("circle", 20, {"plane": "xz", "center": [10.0, 7.0, 50.0], "radius": 30.0})
    assert np.allclose(out[:, 1], 7.0)
    assert np.ptp(out[:, 2]) > 50.0


def test_rotation_90_puts_the_line_on_the_y_axis() -> None:
    out = make("line", 5, {"length": 40.0, "rotation": 90.0})
    assert np.allclose(out[:, 0], 0.0, atol=1e-9)
    assert np.allclose(np.sort(out[:, 1]), [-20.0, -10.0, 0.0, 10.0, 20.0])


def test_altitude_is_honoured() -> None:
    assert np.allclose(make("circle", 8, {"altitude": 33.0})[:, 2], 33.0)
    assert np.allclose(make("grid", 8, {"center": [1.0, 2.0, 3.0], "altitude": 44.0})[:, 2], 44.0)
    assert np.allclose(make("random", 8, {"altitude": 55.0})[:, 2], 55.0)
    planar = make("random", 8, {"altitude": 55.0, "min": [0, 0, 0], "max": [40, 40, 0]})  # z of the box unused
    assert np.allclose(planar[:, 2], 55.0) and np.all(planar[:, :2] <= 40.0)
    assert np.allclose(make("points", 2, {"positions": [[0, 0], [5, 5]], "altitude": 9.0})[:, 2], 9.0)


def test_random_is_reproducible_and_inside_the_box() -> None:
    a, b, c = make("random", 30, seed=5), make("random", 30, seed=5), make("random", 30, seed=6)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(a >= [-199.0, -199.0, 1.0]) and np.all(a <= [199.0, 199.0, 99.0])
    box = make("random", 30, {"min": [0, 0, 10], "max": [50, 50, 20], "separation": 3.0})
    assert np.all(box >= [0, 0, 10]) and np.all(box <= [50, 50, 20]) and min_spacing(box) >= 3.0


def test_points_are_absolute() -> None:
    rows = [[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]]
    assert np.allclose(make("points", 2, {"positions": rows}), rows)


def test_unknown_pattern_suggests_a_name() -> None:
    message = expect_error("pattern", "stra", 5, {})
    assert 'did you mean "star"' in message and "circle" in message


def test_unknown_key_suggests_a_name() -> None:
    message = expect_error("raduis", "circle", 5, {"raduis": 10.0})
    assert 'did you mean "radius"' in message


@pytest.mark.parametrize("key, pattern, params", [
    ("radius", "circle", {"radius": -3.0}),
    ("radius", "heart", {"radius": float("nan")}),
    ("spacing", "grid", {"spacing": float("inf")}),
    ("radius", "star", {"radius": True}),
    ("length", "line", {"length": "100"}),
    ("points", "star", {"points": 2}),
    ("points", "star", {"points": 4.5}),
    ("inner", "star", {"inner": 1.0}),
    ("turns", "spiral", {"turns": 0}),
    ("width", "ring", {"radius": 10.0, "width": 20.0}),
    ("columns", "grid", {"columns": -1}),
    ("rotation", "line", {"rotation": False}),
    ("plane", "circle", {"plane": "yz"}),
    ("center", "circle", {"center": [1.0]}),
    ("altitude", "circle", {"altitude": "high"}),
    ("positions", "points", {"positions": [[0, 0, 0]]}),
    ("positions", "points", {}),
    ("max", "random", {"min": [0, 0, 50], "max": [10, 10, 40]}),
    ("margin", "random", {"margin": 300.0}),
    ("separation", "random", {"separation": -1.0}),
])
def test_bad_values_name_their_key(key: str, pattern: str, params: dict) -> None:
    expect_error(key, pattern, 3, params)


def test_bool_message_says_what_was_given() -> None:
    assert expect_error("radius", "circle", 3, {"radius": True}).endswith("got true")


def test_count_must_be_positive() -> None:
    expect_error("count", "circle", 0, {})


@pytest.mark.parametrize("pattern, key, params", [
    ("circle", "radius", {"radius": 5.0}),
    ("grid", "spacing", {"spacing": 0.5}),
    ("line", "length", {"length": 10.0}),
    ("points", "positions", {"positions": [[0, 0, 0], [0.5, 0, 0], [9, 9, 9]]}),
])
def test_too_small_formation_is_rejected(pattern: str, key: str, params: dict) -> None:
    n = 3 if pattern == "points" else 100
    message = expect_error(key, pattern, n, params, d_safe=2.0)
    assert "closer than d_safe 2 m" in message


def test_random_that_cannot_fit() -> None:
    message = expect_error("separation", "random", 50, {"min": [0, 0, 0], "max": [10, 10, 10], "separation": 8.0})
    assert message.startswith("separation: cannot place 50 points at least 8 m apart in the box")


def test_random_downwash_makes_the_separation_ellipsoidal():
    import numpy as np
    from nbsdmpc.patterns import slots
    pts = slots("random", 40, {"separation": 0.75, "downwash": 2.0}, rng=np.random.default_rng(0),
                center=[0, 0, 2.5], workspace_min=[-2.5, -2.5, 0], workspace_max=[2.5, 2.5, 5], d_safe=0.35)
    scaled = pts / np.array([1.0, 1.0, 2.0])
    gaps = np.linalg.norm(scaled[:, None] - scaled[None], axis=2) + np.eye(40) * 9
    assert gaps.min() >= 0.75
