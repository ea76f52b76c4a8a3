"""Formation shapes: turn a pattern name and its parameters into n target slots (metres)."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError, did_you_mean

# Keys every drawn pattern accepts. None means "derived": center -> the given centre,
# altitude -> the z of the centre.
COMMON: dict[str, object] = {"center": None, "altitude": None, "rotation": 0.0, "plane": "xy"}

# Pattern name -> {param name: default}. None means the default is derived at call time
# (ring width = 0.3 * radius, random separation = 2 * d_safe, margin = d_safe, box = workspace
# shrunk by margin; points positions are required). `random` and `points` are absolute
# placements, so they take no center/rotation/plane.
PATTERNS: dict[str, dict[str, object]] = {
    "grid": {"spacing": 10.0, "columns": 0, **COMMON},
    "circle": {"radius": 50.0, **COMMON},
    "ring": {"radius": 50.0, "width": None, **COMMON},
    "star": {"radius": 50.0, "points": 5, "inner": 0.4, **COMMON},
    "spiral": {"radius": 50.0, "turns": 2.0, "inner": 0.1, **COMMON},
    "heart": {"radius": 50.0, **COMMON},
    "line": {"length": 100.0, **COMMON},
    "random": {"separation": None, "min": None, "max": None, "margin": None, "altitude": None, "downwash": 1.0},
    "points": {"positions": None, "altitude": None},
}

# The key to blame when the slots end up closer than d_safe.
SIZE_KEY: dict[str, str] = {"grid": "spacing", "random": "separation", "points": "positions", "line": "length"}

RANDOM_ATTEMPTS_PER_POINT = 100  # rejection-sampling budget: this many candidates per point, plus 1000


# ---------------------------------------------------------------- validation helpers


def _show(value: Any) -> str:
    """Render a user value the way it looked in the file (strings quoted, booleans lower-case)."""
    if isinstance(value, (str, bool)) or value is None:
        return json.dumps(value)
    if isinstance(value, np.ndarray):
        return _show(value.tolist())
    return repr(value)


def _is_number(value: Any) -> bool:
    """True for a real number that is not a boolean (True is not 1 in a scenario file)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _range_text(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    """Describe an allowed range, e.g. '> 0', '>= 0', 'in (0, 1)'."""
    if high is None:
        return "" if low is None else f" {'>' if low_open else '>='} {low:g}"
    if low is None:
        return f" {'<' if high_open else '<='} {high:g}"
    return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def _number(key: str, value: Any, low: float | None = None, high: float | None = None,
            low_open: bool = True, high_open: bool = False) -> float:
    """Check that a parameter is a finite real number inside a range and return it as float."""
    text = _range_text(low, high, low_open, high_open)
    ok = _is_number(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        raise InputError(f"{key}: expected a finite number{text}, got {_show(value)}")
    return float(value)


def _integer(key: str, value: Any, low: int) -> int:
    """Check that a parameter is an integer >= low (booleans and 5.5 are rejected)."""
    integral = isinstance(value, numbers.Integral) or (_is_number(value) and float(value).is_integer())
    if not (_is_number(value) and integral and value >= low):
        raise InputError(f"{key}: expected an integer >= {low}, got {_show(value)}")
    return int(value)


def _vector(key: str, value: Any, sizes: tuple[int, ...], what: str) -> np.ndarray:
    """Check that a parameter is a list of finite numbers with one of the allowed lengths."""
    items = list(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if items is None or len(items) not in sizes or not all(_is_number(v) and math.isfinite(v) for v in items):
        raise InputError(f"{key}: expected {what}, got {_show(value)}")
    return np.array(items, dtype=float)


def _check_keys(pattern: str, params: Mapping[str, Any]) -> None:
    """Reject keys the pattern does not know, suggesting the closest known one."""
    known = PATTERNS[pattern]
    for key in params:
        if key not in known:
            raise InputError(f'{key}: unknown key for pattern "{pattern}"{did_you_mean(str(key), known)}; '
                             f"expected one of {', '.join(sorted(known))}")


def _check_pattern(pattern: Any) -> str:
    """Return the pattern name, or raise with a did-you-mean for an unknown one."""
    if isinstance(pattern, str) and pattern in PATTERNS:
        return pattern
    hint = did_you_mean(pattern, PATTERNS) if isinstance(pattern, str) else ""
    raise InputError(f"pattern: unknown pattern {_show(pattern)}{hint}; expected one of {', '.join(sorted(PATTERNS))}")


# ---------------------------------------------------------------- geometry helpers


def resample_polyline(points: np.ndarray, n: int, *, closed: bool) -> np.ndarray:
    """Return n points evenly spaced by arc length along a polyline (closed: the loop back counts)."""
    pts = np.asarray(points, dtype=float)
    if closed:
        pts = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 0])  # drop repeated vertices so arc length is increasing
    pts, seg = pts[keep], seg[seg > 0]
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    if total == 0:
        return np.repeat(pts[:1], n, axis=0)
    if closed:
        s = np.arange(n) * total / n
    else:
        s = np.array([total / 2]) if n == 1 else np.linspace(0.0, total, n)
    return np.column_stack([np.interp(s, arc, pts[:, k]) for k in range(pts.shape[1])])


def _place(shape: np.ndarray, center: np.ndarray, rotation_deg: float, plane: str) -> np.ndarray:
    """Rotate a 2-D shape about its origin and draw it in the xy or xz plane through the centre."""
    a = math.radians(rotation_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    uv = shape @ rot.T
    out = np.repeat(center[None, :], len(uv), axis=0)
    out[:, 0] += uv[:, 0]
    out[:, 2 if plane == "xz" else 1] += uv[:, 1]
    return out


def _resolve_center(p: Mapping[str, Any], default: np.ndarray) -> np.ndarray:
    """The formation centre: the user's [x, y] or [x, y, z] over the default, altitude over z."""
    center = default.copy()
    if p.get("center") is not None:
        given = _vector("center", p["center"], (2, 3), "[x, y] or [x, y, z] finite numbers")
        center[: len(given)] = given
    if p.get("altitude") is not None:
        center[2] = _number("altitude", p["altitude"])
    return center


def formation_radius(slots: np.ndarray, center: Sequence[float]) -> float:
    """Largest horizontal distance of a slot from the centre (bounds the formation's rotation speed)."""
    xy = np.asarray(slots, dtype=float)[:, :2] - np.asarray(center, dtype=float)[:2]
    return float(np.max(np.hypot(xy[:, 0], xy[:, 1]))) if len(xy) else 0.0


def min_spacing(points: np.ndarray) -> float:
    """Smallest pairwise Euclidean distance (inf for fewer than two points)."""
    if len(points) < 2:
        return math.inf
    dist, _ = cKDTree(points).query(points, k=2)
    return float(np.min(dist[:, 1]))


# ---------------------------------------------------------------- 2-D shapes (centred on the origin)


def _grid(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """Rows of `columns` points `spacing` apart, filled row by row, bounding box centred."""
    spacing = _number("spacing", p["spacing"], low=0)
    columns = _integer("columns", p["columns"], 0) or math.ceil(math.sqrt(n))
    columns = min(columns, n)
    rows = math.ceil(n / columns)
    k = np.arange(n)
    col, row = k % columns, k // columns
    return np.column_stack([(col - (columns - 1) / 2) * spacing, (row - (rows - 1) / 2) * spacing])


def _circle(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly on a circle, the first on +x."""
    radius = _number("radius", p["radius"], low=0)
    a = 2 * np.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(a), np.sin(a)])


def _ring_layout(n: int, r_in: float, r_out: float, m: int) -> np.ndarray:
    """n points on m concentric circles from r_in to r_out, counts proportional to circumference."""
    radii = np.array([(r_in + r_out) / 2]) if m == 1 else np.linspace(r_in, r_out, m)
    share = n * radii / radii.sum()
    counts = np.floor(share).astype(int)
    extra = n - counts.sum()
    counts[np.argsort(counts - share)[:extra]] += 1  # largest remainders get the leftover points
    rings = []
    for k, (r, c) in enumerate(zip(radii, counts)):
        if c:
            a = 2 * np.pi * (np.arange(c) + 0.5 * (k % 2)) / c  # stagger odd circles by half a step
            rings.append(r * np.column_stack([np.cos(a), np.sin(a)]))
    return np.vstack(rings)


def _ring(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """A filled annulus: concentric circles whose along-circle spacing matches the spacing between them."""
    radius = _number("radius", p["radius"], low=0)
    width = 0.3 * radius if p["width"] is None else _number("width", p["width"], low=0, high=radius)
    r_in, r_mean = radius - width, radius - width / 2
    # m circles: along-circle spacing 2*pi*m*r_mean/n equals radial spacing width/(m-1)
    # when m(m-1) = n*width/(2*pi*r_mean).
    c = n * width / (2 * np.pi * r_mean)
    m0 = max(1, round((1 + math.sqrt(1 + 4 * c)) / 2))
    candidates = [m for m in (m0 - 1, m0, m0 + 1) if 1 <= m <= n]
    layouts = [_ring_layout(n, r_in, radius, m) for m in candidates]
    return max(layouts, key=min_spacing)  # the row count that spreads the points most evenly


def _star(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly along a star outline with `points` tips, one tip on +y."""
    radius = _number("radius", p["radius"], low=0)
    tips = _integer("points", p["points"], 3)
    inner = _number("inner", p["inner"], low=0, high=1, high_open=True)
    k = np.arange(2 * tips)
    r = np.where(k % 2 == 0, radius, inner * radius)
    a = np.pi / 2 + k * np.pi / tips
    return resample_polyline(np.column_stack([r * np.cos(a), r * np.sin(a)]), n, closed=True)


def _spiral(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly by arc length along an Archimedean spiral from inner*radius to radius."""
    radius = _number("radius", p["radius"], low=0)
    turns = _number("turns", p["turns"], low=0)
    inner = _number("inner", p["inner"], low=0, high=1, low_open=False, high_open=True)
    theta = np.linspace(0.0, 2 * np.pi * turns, max(2000, int(2000 * turns)))
    r = radius * (inner + (1 - inner) * theta / theta[-1])
    return resample_polyline(np.column_stack([r * np.cos(theta), r * np.sin(theta)]), n, closed=False)


def _heart(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly along the classic heart curve, bounding box centred, half-extent = radius."""
    radius = _number("radius", p["radius"], low=0)
    t = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    x = 16 * np.sin(t) ** 3
    y = 13 * np.cos(t) - 5 * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)
    curve = np.column_stack([x, y])
    lo, hi = curve.min(axis=0), curve.max(axis=0)
    curve = (curve - (lo + hi) / 2) * (radius / np.max((hi - lo) / 2))
    return resample_polyline(curve, n, closed=True)


def _line(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly along a segment of `length` on the x axis (one point: the centre)."""
    length = _number("length", p["length"], low=0)
    x = np.zeros(1) if n == 1 else np.linspace(-length / 2, length / 2, n)
    return np.column_stack([x, np.zeros_like(x)])


SHAPES: dict[str, Callable[[int, Mapping[str, Any]], np.ndarray]] = {
    "grid": _grid, "circle": _circle, "ring": _ring, "star": _star,
    "spiral": _spiral, "heart": _heart, "line": _line,
}


# ---------------------------------------------------------------- absolute placements


def _random_box(p: Mapping[str, Any], workspace_min: Sequence[float], workspace_max: Sequence[float],
                d_safe: float, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """The sampling box: the user's min/max, else the workspace shrunk by margin (only x, y when planar)."""
    margin = d_safe if p["margin"] is None else _number("margin", p["margin"], low=0, low_open=False)
    lo = np.asarray(workspace_min, dtype=float) + margin
    hi = np.asarray(workspace_max, dtype=float) - margin
    if p["min"] is not None:
        lo = _vector("min", p["min"], (3,), "[x, y, z] finite numbers")
    if p["max"] is not None:
        hi = _vector("max", p["max"], (3,), "[x, y, z] finite numbers")
    if np.any(lo[:dims] > hi[:dims]):
        key = "max" if p["max"] is not None else "min" if p["min"] is not None else "margin"
        raise InputError(f"{key}: the random box {lo.tolist()} to {hi.tolist()} is empty; "
                         f"expected min <= max on every axis")
    return lo, hi


def _random(n: int, p: Mapping[str, Any], rng: np.random.Generator, workspace_min: Sequence[float],
            workspace_max: Sequence[float], d_safe: float) -> np.ndarray:
    """Uniform points at least `separation` apart, by rejection sampling with a bounded budget.

    With `downwash` c the separation is ellipsoidal, ||diag(1, 1, 1/c) (p_i - p_j)||, as collisions are."""
    sep = 2 * d_safe if p["separation"] is None else _number("separation", p["separation"], low=0, low_open=False)
    c = _number("downwash", p["downwash"], low=0)
    planar = p["altitude"] is not None
    dims = 2 if planar else 3
    metric = np.array([1.0, 1.0, 1.0 / c])[:dims]
    lo, hi = _random_box(p, workspace_min, workspace_max, d_safe, dims)
    placed = np.empty((n, dims))
    count, attempts, budget = 0, 0, RANDOM_ATTEMPTS_PER_POINT * n + 1000
    while count < n and attempts < budget:
        for cand in rng.uniform(lo[:dims], hi[:dims], size=(min(256, budget - attempts), dims)):
            attempts += 1
            if count == 0 or np.min(np.sum(((placed[:count] - cand) * metric) ** 2, axis=1)) >= sep * sep:
                placed[count] = cand
                count += 1
                if count == n:
                    break
    if count < n:
        box = f"{np.round(lo[:dims], 3).tolist()} to {np.round(hi[:dims], 3).tolist()}"
        raise InputError(f"separation: cannot place {n} points at least {sep:g} m apart in the box {box} "
                         f"(placed {count} in {attempts} attempts); lower separation or count, or enlarge the box")
    if planar:
        placed = np.column_stack([placed, np.full(n, _number("altitude", p["altitude"]))])
    return placed


def _points(n: int, p: Mapping[str, Any], center: np.ndarray) -> np.ndarray:
    """The user's absolute [x, y, z] (or [x, y] at the altitude) rows, exactly n of them."""
    rows = p["positions"]
    if rows is None:
        raise InputError(f'positions: required for pattern "points"; expected {n} [x, y, z] rows')
    if not isinstance(rows, (list, tuple, np.ndarray)):
        raise InputError(f"positions: expected a list of [x, y, z] rows, got {_show(rows)}")
    if len(rows) != n:
        raise InputError(f"positions: expected {n} points, got {len(rows)}")
    z = center[2] if p["altitude"] is None else _number("altitude", p["altitude"])
    out = np.full((n, 3), z)
    for i, row in enumerate(rows):
        v = _vector(f"positions[{i}]", row, (2, 3), "[x, y] or [x, y, z] finite numbers")
        out[i, : len(v)] = v
    return out


# ---------------------------------------------------------------- entry point


def slots(pattern: str, n: int, params: Mapping[str, Any], *, rng: np.random.Generator,
          center: Sequence[float], workspace_min: Sequence[float], workspace_max: Sequence[float],
          d_safe: float) -> np.ndarray:
    """The (n, 3) target positions of a formation, checked to be at least d_safe apart."""
    pattern = _check_pattern(pattern)
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise InputError(f"count: expected at least 1 agent, got {_show(n)}")
    n = int(n)
    _check_keys(pattern, params)
    p = {**PATTERNS[pattern], **params}
    default_center = np.asarray(center, dtype=float)
    if pattern == "random":
        out = _random(n, p, rng, workspace_min, workspace_max, d_safe)
    elif pattern == "points":
        out = _points(n, p, default_center)
    else:
        plane = p["plane"]
        if plane not in ("xy", "xz"):
            hint = did_you_mean(plane, ("xy", "xz")) if isinstance(plane, str) else ""
            raise InputError(f'plane: expected "xy" or "xz"{hint}, got {_show(plane)}')
        rotation = _number("rotation", p["rotation"])
        out = _place(SHAPES[pattern](n, p), _resolve_center(p, default_center), rotation, plane)
    _check_spacing(pattern, out, d_safe)
    return out


def _check_spacing(pattern: str, out: np.ndarray, d_safe: float) -> None:
    """Raise, blaming the pattern's size key, when two slots are closer than d_safe."""
    gap = min_spacing(out)
    if gap < d_safe:
        key = SIZE_KEY.get(pattern, "radius")
        fix = "move the positions apart" if pattern == "points" else "make the formation larger"
        raise InputError(f'{key}: the {len(out)} slots of "{pattern}" lie {gap:.3g} m apart, '
                         f"closer than d_safe {d_safe:g} m; {fix}")
