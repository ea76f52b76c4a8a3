"""Formation shapes: turn a pattern name and its parameters into n target slots (metres)."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError, did_you_mean

# Keys every drawn pattern accepts. None means "derived": center -> the given centre,
# altitude -> the z of the centre.
COMMON: dict[str, object] = {"center": None, "altitude": None, "rotation": 0.0, "plane": "xy"}

# Pattern name -> {param name: default}. None means the default is derived at call time
# (ring width = 0.3 * radius, random separation = 2 * d_safe, margin = d_safe, box = workspace
# shrunk by margin; points need positions or a file, text its text, image its file). `random` and
# `points` are absolute placements, so they take no center/rotation/plane; `globe` is 3-D (no plane).
PATTERNS: dict[str, dict[str, object]] = {
    "grid": {"spacing": 10.0, "columns": 0, **COMMON},
    "circle": {"radius": 50.0, **COMMON},
    "ring": {"radius": 50.0, "width": None, **COMMON},
    "star": {"radius": 50.0, "points": 5, "inner": 0.4, **COMMON},
    "spiral": {"radius": 50.0, "turns": 2.0, "inner": 0.1, **COMMON},
    "heart": {"radius": 50.0, **COMMON},
    "line": {"length": 100.0, **COMMON},
    "crossing": {"length": 100.0, "offset": 60.0, "end": False, **COMMON},
    "lines": {"length": 100.0, "gap": 60.0, "swap": False, **COMMON},
    "wave": {"length": 100.0, "amplitude": 10.0, "periods": 2.0, **COMMON},
    "text": {"text": None, "height": 20.0, "width": None, "font": "DejaVu Sans", **COMMON},
    "image": {"file": None, "height": 50.0, "width": None, "threshold": 0.5, **COMMON},
    "globe": {"radius": 50.0, "center": None, "altitude": None, "rotation": 0.0},
    "random": {"separation": None, "min": None, "max": None, "margin": None, "altitude": None, "downwash": 1.0},
    "points": {"positions": None, "file": None, "altitude": None},
}

# The key to blame when the slots end up closer than d_safe.
SIZE_KEY: dict[str, str] = {"grid": "spacing", "random": "separation", "points": "positions", "line": "length",
                            "crossing": "length", "lines": "length",
                            "wave": "length", "text": "height", "image": "height"}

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


def _crossing(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """Two streams that cross at right angles: the first ceil(n/2) slots evenly along a segment of `length`
    parallel to y at x = -offset, the others along one parallel to x at y = -offset; with `end` = true at
    x = +offset and y = +offset. Slot i of the start and of the end formation are the same stream's ends."""
    length = _number("length", p["length"], low=0)
    offset = _number("offset", p["offset"], low=0)
    if not isinstance(p["end"], bool):
        raise InputError(f"end: expected true or false, got {_show(p['end'])}")
    side = offset if p["end"] else -offset
    first = (n + 1) // 2
    a, b = _line(first, p)[:, 0], _line(n - first, p)[:, 0] if n > first else np.zeros(0)
    return np.vstack([np.column_stack([np.full(first, side), a]), np.column_stack([b, np.full(len(b), side)])])


def _lines(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """Two parallel rows facing each other: the first ceil(n/2) slots evenly along a segment of `length`
    parallel to x at y = +gap/2, the others at y = -gap/2; with `swap` = true the rows exchanged, so slot i
    of the start and of the swapped formation are the two ends of a head-on crossing."""
    gap = _number("gap", p["gap"], low=0)
    if not isinstance(p["swap"], bool):
        raise InputError(f"swap: expected true or false, got {_show(p['swap'])}")
    first = (n + 1) // 2
    a, b = _line(first, p)[:, 0], _line(n - first, p)[:, 0] if n > first else np.zeros(0)
    side = -gap / 2 if p["swap"] else gap / 2
    return np.vstack([np.column_stack([a, np.full(first, side)]), np.column_stack([b, np.full(len(b), -side)])])


def _wave(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly by arc length along y = amplitude sin(2 pi periods x / length), x centred."""
    length = _number("length", p["length"], low=0)
    amplitude = _number("amplitude", p["amplitude"], low=0, low_open=False)
    periods = _number("periods", p["periods"], low=0, low_open=False)
    x = np.linspace(-length / 2, length / 2, max(2000, int(400 * periods)))
    curve = np.column_stack([x, amplitude * np.sin(2 * np.pi * periods * (x + length / 2) / length)])
    return resample_polyline(curve, n, closed=False)


def _fit(shape: np.ndarray, p: Mapping[str, Any]) -> np.ndarray:
    """Scale a drawing uniformly so its bounding box fits `height` (and `width` if given), centred."""
    height = _number("height", p["height"], low=0)
    lo, hi = shape.min(axis=0), shape.max(axis=0)
    extent = np.maximum(hi - lo, 1e-12)
    scale = height / extent[1]
    if p["width"] is not None:
        scale = min(scale, _number("width", p["width"], low=0) / extent[0])
    return (shape - (lo + hi) / 2) * scale


def sample_contours(contours: Sequence[np.ndarray], n: int) -> np.ndarray:
    """n points evenly spaced by arc length along several closed contours taken as one path."""
    starts, steps = [], []
    for c in contours:
        loop = np.vstack([c, c[:1]])
        starts.append(loop[:-1])
        steps.append(np.diff(loop, axis=0))
    start, step = np.vstack(starts), np.vstack(steps)
    length = np.linalg.norm(step, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(length)])
    s = (np.arange(n) + 0.5) * arc[-1] / n
    seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(length) - 1)
    u = (s - arc[seg]) / np.where(length[seg] > 0, length[seg], 1.0)
    return start[seg] + u[:, None] * step[seg]


def glyph_contours(path, per_curve: int = 16) -> list[np.ndarray]:
    """The closed outlines of a matplotlib Path, its Bezier curves evaluated at per_curve points each."""
    from matplotlib.path import Path as MplPath

    contours, current = [], []
    for segment, code in path.iter_bezier():
        if code == MplPath.MOVETO:
            contours.append(current)
            current = [segment.control_points[0]]
        elif code != MplPath.CLOSEPOLY:
            steps = 1 if code == MplPath.LINETO else per_curve
            current.extend(segment(np.linspace(0.0, 1.0, steps + 1)[1:]))
    contours.append(current)
    return [np.array(c) for c in contours if len(c) > 2]


def _text(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n points evenly along the glyph outlines of `text` (matplotlib TextPath), fitted to height/width."""
    from matplotlib.font_manager import FontProperties, findfont
    from matplotlib.textpath import TextPath

    text = p["text"]
    if not isinstance(text, str) or not text.strip():
        raise InputError(f'text: expected a non-empty string for pattern "text", got {_show(text)}')
    font = p["font"]
    prop = FontProperties(family=font)
    try:
        findfont(prop, fallback_to_default=False)
    except (ValueError, TypeError):
        raise InputError(f"font: no installed font named {_show(font)}; expected a font family such as "
                         f'"DejaVu Sans"') from None
    contours = glyph_contours(TextPath((0, 0), text, size=1.0, prop=prop))
    if not contours:
        raise InputError(f"text: {_show(text)} has no visible glyphs; expected letters or digits")
    outline = np.vstack(contours)  # the glyphs' bounding box sets the size, not the samples'
    return _fit(np.vstack([sample_contours(contours, n), outline.min(axis=0), outline.max(axis=0)]), p)[:n]


def farthest_points(candidates: np.ndarray, n: int) -> np.ndarray:
    """Indices of n well-spread candidates: greedy farthest-point selection from the first one."""
    chosen = np.empty(n, dtype=int)
    chosen[0] = 0
    dist = np.linalg.norm(candidates - candidates[0], axis=1)
    for k in range(1, n):
        chosen[k] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(candidates - candidates[chosen[k]], axis=1))
    return chosen


def _image(n: int, p: Mapping[str, Any]) -> np.ndarray:
    """n well-spread dark pixels of a black-and-white PNG (row 0 at the top), fitted to height/width."""
    from matplotlib.image import imread

    path = p["file"]
    try:
        img = np.asarray(imread(path), dtype=float)
    except (OSError, ValueError, SyntaxError) as exc:
        raise InputError(f"file: cannot read {path} as a PNG ({exc}); expected a black-and-white PNG") from None
    if img.max() > 1.0:  # 8-bit values (matplotlib gives PNGs as floats in [0, 1])
        img = img / 255.0
    gray = img if img.ndim == 2 else img[..., :3].mean(axis=2)
    alpha = np.ones_like(gray) if img.ndim == 2 or img.shape[2] < 4 else img[..., 3]
    threshold = _number("threshold", p["threshold"], low=0, high=1, high_open=True)
    rows, cols = np.nonzero((gray < threshold) & (alpha >= 0.5))
    if len(rows) < n:
        raise InputError(f"file: {path} has {len(rows)} dark pixels (below threshold {threshold:g}); "
                         f"expected at least {n}, one per drone")
    pixels = np.column_stack([cols, -rows]).astype(float)
    order = np.lexsort((pixels[:, 0], -pixels[:, 1]))  # start from the top-left dark pixel
    pixels = pixels[order]
    picked = pixels[farthest_points(pixels, n)]
    lo, hi = pixels.min(axis=0) - 0.5, pixels.max(axis=0) + 0.5  # the drawing's box, pixel edges included
    return _fit(np.vstack([picked, lo, hi]), p)[:n]


SHAPES: dict[str, Callable[[int, Mapping[str, Any]], np.ndarray]] = {
    "grid": _grid, "circle": _circle, "ring": _ring, "star": _star,
    "spiral": _spiral, "heart": _heart, "line": _line, "crossing": _crossing, "lines": _lines,
    "wave": _wave, "text": _text,
    "image": _image,
}


def _globe(n: int, p: Mapping[str, Any], center: np.ndarray) -> np.ndarray:
    """n points evenly on a sphere (Fibonacci lattice, poles on the vertical axis), turned by `rotation`."""
    radius = _number("radius", p["radius"], low=0)
    a0 = math.radians(_number("rotation", p["rotation"]))
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    ring = np.sqrt(1.0 - z**2)
    a = a0 + np.pi * (3.0 - math.sqrt(5.0)) * np.arange(n)  # the golden angle
    return center + radius * np.column_stack([ring * np.cos(a), ring * np.sin(a), z])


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


def _read_points_csv(path: Path, n: int) -> np.ndarray:
    """Rows x,y[,z] of a CSV file (an optional header line), n of them well spread if there are more."""
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8-sig").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"file: cannot read {path} ({exc}); expected a CSV of x,y,z rows") from None
    lines = [ln for ln in lines if ln]
    if lines and lines[0].replace(" ", "").lower() in ("x,y,z", "x,y"):
        lines = lines[1:]
    rows = []
    for lineno, line in enumerate(lines, start=1):
        try:
            rows.append(_vector("file", [float(c) for c in line.split(",")], (2, 3), "x,y or x,y,z"))
        except (ValueError, InputError):
            raise InputError(f"file: {path} row {lineno} is {line!r}; expected x,y or x,y,z finite numbers") from None
    if len({len(r) for r in rows}) > 1:
        raise InputError(f"file: {path} mixes rows of 2 and 3 values; expected x,y,z on every row")
    if len(rows) < n:
        raise InputError(f"file: {path} has {len(rows)} points; expected at least {n}, one per drone")
    pts = np.array(rows)
    return pts[np.sort(farthest_points(pts, n))] if len(pts) > n else pts


def _points(n: int, p: Mapping[str, Any], center: np.ndarray) -> np.ndarray:
    """The user's absolute [x, y, z] (or [x, y] at the altitude) rows, exactly n of them, inline or from a CSV."""
    rows = p["positions"]
    if (rows is None) == (p["file"] is None):
        raise InputError(f'positions: pattern "points" needs either positions ({n} [x, y, z] rows) or file '
                         f"(a CSV of x,y,z rows), not both or neither")
    if p["file"] is not None:
        rows = _read_points_csv(p["file"], n)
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
          d_safe: float, base_dir: str | Path | None = None) -> np.ndarray:
    """The (n, 3) target positions of a formation, checked to be at least d_safe apart.

    A relative `file` (image, points) is taken relative to `base_dir` (the scenario file's folder)."""
    pattern = _check_pattern(pattern)
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise InputError(f"count: expected at least 1 agent, got {_show(n)}")
    n = int(n)
    _check_keys(pattern, params)
    p = {**PATTERNS[pattern], **params}
    if p.get("file") is not None:
        p["file"] = _resolve_file(p["file"], base_dir)
    default_center = np.asarray(center, dtype=float)
    if pattern == "random":
        out = _random(n, p, rng, workspace_min, workspace_max, d_safe)
    elif pattern == "points":
        out = _points(n, p, default_center)
    elif pattern == "globe":
        out = _globe(n, p, _resolve_center(p, default_center))
    else:
        plane = p["plane"]
        if plane not in ("xy", "xz"):
            hint = did_you_mean(plane, ("xy", "xz")) if isinstance(plane, str) else ""
            raise InputError(f'plane: expected "xy" or "xz"{hint}, got {_show(plane)}')
        rotation = _number("rotation", p["rotation"])
        out = _place(SHAPES[pattern](n, p), _resolve_center(p, default_center), rotation, plane)
    from_file = pattern == "points" and p["file"] is not None
    _check_spacing(pattern, out, d_safe, "file" if from_file else SIZE_KEY.get(pattern, "radius"))
    return out


def _resolve_file(value: Any, base_dir: str | Path | None) -> Path:
    """A pattern's `file` as a path, relative ones taken from base_dir; it must exist."""
    if not isinstance(value, str) or not value:
        raise InputError(f"file: expected a file name string, got {_show(value)}")
    path = Path(value).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise InputError(f"file: {path} does not exist; expected a file (relative to the scenario file)")
    return path


def _check_spacing(pattern: str, out: np.ndarray, d_safe: float, key: str) -> None:
    """Raise, blaming the pattern's size key, when two slots are closer than d_safe."""
    gap = min_spacing(out)
    if gap < d_safe:
        fix = "move the positions apart" if pattern == "points" else "make the formation larger"
        raise InputError(f'{key}: the {len(out)} slots of "{pattern}" lie {gap:.3g} m apart, '
                         f"closer than d_safe {d_safe:g} m; {fix}")
