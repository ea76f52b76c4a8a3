"""Tests for nbsdmpc.problem.patterns: slot counts, spacing, transforms and the InputError messages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.problem.patterns import PATTERNS, formation_radius, glyph_contours, min_spacing, resample_polyline, slots

CENTER = (0.0, 0.0, 20.0)
D_SAFE = 1.0


def make(pattern: str, n: int, params: dict | None = None, seed: int = 0, d_safe: float = D_SAFE) -> np.ndarray:
    """Call slots() in a 400 x 400 x 100 m workspace centred on the origin."""
    return slots(pattern, n, params or {}, rng=np.random.default_rng(seed), center=CENTER,
                 workspace_min=(-200.0, -200.0, 0.0), workspace_max=(200.0, 200.0, 100.0), d_safe=d_safe)


IMAGE = Path(__file__).parent / "data" / "ring_and_bar.png"  # a black ring and bar on white, 80 x 60 px


def sized(pattern: str, n: int) -> dict:
    """Parameters large enough that n slots sit at least D_SAFE apart."""
    if pattern == "points":
        return {"positions": [[3.0 * i, 0.0, 10.0] for i in range(n)]}
    if pattern == "text":
        return {"text": "Hi!", "height": 60.0}
    if pattern == "image":
        return {"file": str(IMAGE), "height": 80.0}
    if pattern == "wave":
        return {"length": 300.0}
    if pattern == "globe":
        return {"radius": 30.0}
    if pattern in ("circle", "ring", "star", "spiral", "heart"):
        return {"radius": 150.0}
    if pattern == "line":
        return {"length": 300.0}
    if pattern == "crossing":
        return {"length": 300.0, "offset": 180.0}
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
    assert any(np.allclose(p[:2] - np.array(CENTER[:2]), [0.0, 40.0]) for p in out), out  # any(), not np.any(generator)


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


def test_crossing_streams_fly_west_to_east_and_south_to_north() -> None:
    """Slot i of the start and of the end formation are one stream's ends: the first half moves along +x
    at a fixed y, the rest along +y at a fixed x, so the two streams cross at right angles."""
    start = make("crossing", 7, {"length": 60.0, "offset": 40.0})
    end = make("crossing", 7, {"length": 60.0, "offset": 40.0, "end": True})
    move = end - start
    np.testing.assert_allclose(move[:4], np.tile([80.0, 0.0, 0.0], (4, 1)))
    np.testing.assert_allclose(move[4:], np.tile([0.0, 80.0, 0.0], (3, 1)))
    np.testing.assert_allclose(start[:4, 0], -40.0)
    np.testing.assert_allclose(np.sort(start[:4, 1]), [-30.0, -10.0, 10.0, 30.0])


def test_lines_swap_rows_head_on() -> None:
    """Slot i of the rows and of the swapped rows are the two ends of a head-on crossing at the same x."""
    start = make("lines", 8, {"length": 30.0, "gap": 20.0})
    end = make("lines", 8, {"length": 30.0, "gap": 20.0, "swap": True})
    np.testing.assert_allclose(start[:4, 1], 10.0)
    np.testing.assert_allclose(start[4:, 1], -10.0)
    np.testing.assert_allclose(end[:, :2], start[:, :2] * [1.0, -1.0])
    np.testing.assert_allclose(np.sort(start[:4, 0]), [-15.0, -5.0, 5.0, 15.0])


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
    ("end", "crossing", {"end": 1}),
    ("offset", "crossing", {"offset": -5.0}),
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
    from nbsdmpc.problem.patterns import slots
    pts = slots("random", 40, {"separation": 0.75, "downwash": 2.0}, rng=np.random.default_rng(0),
                center=[0, 0, 2.5], workspace_min=[-2.5, -2.5, 0], workspace_max=[2.5, 2.5, 5], d_safe=0.35)
    scaled = pts / np.array([1.0, 1.0, 2.0])
    gaps = np.linalg.norm(scaled[:, None] - scaled[None], axis=2) + np.eye(40) * 9
    assert gaps.min() >= 0.75


# ---------------------------------------------------------------- show patterns: text, globe, wave, image, points file


@pytest.mark.parametrize("word", ["HELLO", "drones 2027", "ÄÖ"])
@pytest.mark.parametrize("n", [30, 97])
def test_text_gives_n_slots_on_the_glyph_outlines(word: str, n: int) -> None:
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextPath

    HEIGHT = 80.0
    out = make("text", n, {"text": word, "height": HEIGHT, "center": [10.0, 0.0, 20.0]})
    assert out.shape == (n, 3) and min_spacing(out) >= D_SAFE
    assert math.isclose(np.ptp(out[:, 1]), HEIGHT, rel_tol=0.1)  # fitted to the height (samples lie inside)
    # every slot lies on an outline of the glyphs, scaled and centred the same way
    glyphs = TextPath((0, 0), word, size=1.0, prop=FontProperties(family="DejaVu Sans"))
    box = glyphs.get_extents()  # the glyphs' exact bounding box (curves included)
    unit = (out[:, :2] - [10.0, 0.0]) * (box.height / HEIGHT) + [box.x0 + box.width / 2, box.y0 + box.height / 2]
    dense = np.vstack([resample_polyline(c, 4000, closed=True)  # the outlines, finely evaluated, lines too
                       for c in glyph_contours(glyphs, per_curve=400)])
    dist, _ = cKDTree(dense).query(unit)
    assert dist.max() < 0.002 * box.height  # on the outline within 0.2 % of the height


def test_text_fits_the_width_and_stands_in_xz() -> None:
    out = make("text", 40, {"text": "WIDE WORD", "height": 50.0, "width": 100.0, "plane": "xz",
                            "center": [0.0, 5.0, 40.0]})
    assert np.ptp(out[:, 0]) <= 100.0 + 1e-9 and np.allclose(out[:, 1], 5.0)


def test_text_too_small_names_height_and_d_safe() -> None:
    message = expect_error("height", "text", 60, {"text": "HELLO", "height": 5.0})
    assert "d_safe" in message


def test_text_bad_font_and_empty_text() -> None:
    expect_error("font", "text", 5, {"text": "A", "font": "No Such Font 123"})
    expect_error("text", "text", 5, {"text": "   "})
    expect_error("text", "text", 5, {})


@pytest.mark.parametrize("n", [1, 12, 500])
def test_globe_slots_lie_on_the_sphere_evenly(n: int) -> None:
    out = make("globe", n, {"radius": 60.0, "center": [5.0, 5.0, 50.0]})
    assert out.shape == (n, 3)
    assert np.allclose(np.linalg.norm(out - [5.0, 5.0, 50.0], axis=1), 60.0)
    if n > 12:  # the Fibonacci lattice: nearest-neighbour gaps within a factor 1.5 of each other
        gaps = cKDTree(out).query(out, k=2)[0][:, 1]
        assert gaps.max() / gaps.min() < 1.5 and gaps.min() >= D_SAFE


def test_globe_too_small_fails() -> None:
    expect_error("radius", "globe", 200, {"radius": 2.0})


def test_wave_follows_its_sine() -> None:
    out = make("wave", 25, {"length": 100.0, "amplitude": 10.0, "periods": 1.5})
    expected = 10.0 * np.sin(2 * np.pi * 1.5 * (out[:, 0] + 50.0) / 100.0)
    assert np.allclose(out[:, 1], expected, atol=1e-2)
    assert np.isclose(out[:, 0].min(), -50.0) and np.isclose(out[:, 0].max(), 50.0)


def test_image_slots_sit_on_dark_pixels() -> None:
    from matplotlib.image import imread

    out = make("image", 40, {"file": str(IMAGE), "height": 60.0})
    assert out.shape == (40, 3) and min_spacing(out) >= D_SAFE
    img = imread(IMAGE)
    dark_rows, dark_cols = np.nonzero(img < 0.5)
    scale = 60.0 / (np.ptp(dark_rows) + 1)  # the drawing's box (dark pixels, edges included) fits the height
    cols = np.round(out[:, 0] / scale + (dark_cols.min() + dark_cols.max()) / 2).astype(int)  # box centred
    rows = np.round(-out[:, 1] / scale + (dark_rows.min() + dark_rows.max()) / 2).astype(int)
    assert np.all(img[rows, cols] < 0.5)


def test_image_errors(tmp_path) -> None:
    expect_error("file", "image", 5, {"file": str(tmp_path / "missing.png")})
    bad = tmp_path / "bad.png"
    bad.write_text("not a png")
    expect_error("file", "image", 5, {"file": str(bad)})
    expect_error("file", "image", 100_000, {"file": str(IMAGE)})  # more drones than dark pixels
    expect_error("height", "image", 300, {"file": str(IMAGE), "height": 10.0})


def test_points_from_csv_relative_to_base_dir_and_resampled(tmp_path) -> None:
    rows = "\n".join(f"{2.0 * i},{0.0},{10.0 + i % 3}" for i in range(50))
    (tmp_path / "cloud.csv").write_text("x,y,z\n" + rows + "\n")
    out = slots("points", 20, {"file": "cloud.csv"}, rng=np.random.default_rng(0), center=CENTER,
                workspace_min=(-200, -200, 0), workspace_max=(200, 200, 100), d_safe=D_SAFE, base_dir=tmp_path)
    assert out.shape == (20, 3)
    source = np.loadtxt(tmp_path / "cloud.csv", delimiter=",", skiprows=1)
    assert all(np.any(np.all(np.isclose(source, p), axis=1)) for p in out)  # chosen from the file's rows
    assert np.ptp(out[:, 0]) > 90.0  # spread over the whole cloud, not its first rows


def test_points_csv_errors(tmp_path) -> None:
    (tmp_path / "few.csv").write_text("0,0,1\n5,0,1\n")
    expect_error("file", "points", 3, {"file": str(tmp_path / "few.csv")})
    (tmp_path / "bad.csv").write_text("0,0,1\n5,zero,1\n9,0,1\n")
    expect_error("file", "points", 3, {"file": str(tmp_path / "bad.csv")})
    (tmp_path / "close.csv").write_text("0,0,1\n0.5,0,1\n9,0,1\n")
    expect_error("file", "points", 3, {"file": str(tmp_path / "close.csv")})
    expect_error("positions", "points", 2, {"file": str(tmp_path / "few.csv"), "positions": [[0, 0], [5, 5]]})


def test_show_patterns_in_a_scenario_file(tmp_path) -> None:
    from nbsdmpc.problem import scenario

    from .conftest import TINY_DI

    (tmp_path / "pic.png").write_bytes(IMAGE.read_bytes())
    text = (TINY_DI.replace("count = 4", "count = 12")
            .replace('formation = { pattern = "random", separation = 0.75 }',
                     'formation = { pattern = "image", file = "pic.png", height = 3.0, plane = "xz", '
                     "center = [0.0, 0.0, 1.5] }"))
    path = tmp_path / "show.toml"
    path.write_text(text)
    sc = scenario.load(path)  # the image is found beside the scenario file
    assert sc.show[0].slots.shape == (12, 3) and min_spacing(sc.show[0].slots) >= sc.d_safe
    path.write_text(text.replace("height = 3.0", "height = 0.5"))
    with pytest.raises(InputError) as info:
        scenario.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: show[0].formation.height: ") and "d_safe" in message and "\n" not in message


def test_hello_text_scenario_spells_two_words() -> None:
    from nbsdmpc.problem import scenario

    sc = scenario.load("hello_text")
    assert [f.pattern for f in sc.show] == ["text", "text"]
    for frame in sc.show:
        assert frame.slots.shape == (sc.n_agents, 3) and min_spacing(frame.slots) >= sc.d_safe
        assert np.allclose(frame.slots[:, 1], 0.0)  # a vertical plane facing the audience


def test_a_spinning_globe_revolves_in_a_scenario(tmp_path) -> None:
    from nbsdmpc.problem import reference, scenario

    from .conftest import TINY_DI

    text = (TINY_DI.replace("count = 4", "count = 20").replace("max = [2.0, 2.0, 3.0]", "max = [2.0, 2.0, 4.0]")
            .replace('formation = { pattern = "random", separation = 0.75 }',
                     'formation = { pattern = "globe", radius = 1.5, center = [0.0, 0.0, 2.0], spin = 0.5 }'))
    path = tmp_path / "globe.toml"
    path.write_text(text)
    sc = scenario.load(path)
    frame = sc.show[0]
    assert np.allclose(np.linalg.norm(frame.slots - [0.0, 0.0, 2.0], axis=1), 1.5) and frame.spin == 0.5
    ref = reference.build(sc)
    a, b = ref.positions(8.0)[0], ref.positions(9.0)[0]
    assert np.allclose(np.linalg.norm(a - [0.0, 0.0, 2.0], axis=1), 1.5)  # still on the sphere ...
    assert np.allclose(a[:, 2], b[:, 2]) and not np.allclose(a, b)  # ... turning about the vertical axis
