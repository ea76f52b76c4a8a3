"""`nbsdmpc animate` on a tiny run, and `nbsdmpc compare --animate`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib import animation
from PIL import Image

from nbsdmpc.cli import main
from nbsdmpc.viz.animate import animate, frame_indices, nearest_distances

from .conftest import TINY_UNICYCLE, write

SHORT = TINY_UNICYCLE.replace("duration = 12.0", "duration = 3.0").replace("at = 6.0", "at = 2.0")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("anim")
    out = tmp / "run"
    assert main(["run", str(write(tmp, SHORT)), "--planner", "decentral", "--workers", "1", "--out", str(out)]) in (0, 1)
    return out


def test_animate_writes_a_gif_of_the_subsampled_run(run_dir, tmp_path, capsys):
    out = tmp_path / "show.gif"
    assert main(["animate", str(run_dir), "--out", str(out), "--max-frames", "6"]) == 0
    assert "6 frames" in capsys.readouterr().out
    with Image.open(out) as gif:
        assert gif.n_frames == 6 and gif.size[0] > gif.size[1] > 100  # two views side by side
        gif.seek(3)
        lit = np.asarray(gif.convert("RGB"), dtype=int)
    assert (lit.sum(axis=2) > 600).sum() > 10  # bright points on the dark background
    assert sorted(p.name for p in tmp_path.iterdir()) == ["show.gif"]  # no temp file left


def test_default_output_is_show_gif_in_the_run(run_dir):
    copy = run_dir.parent / "copy"
    shutil.copytree(run_dir, copy)
    result = animate(copy, max_frames=3)
    assert result.path == copy / "show.gif" and result.path.is_file() and result.frames == 3


def test_near_misses_are_counted_against_d_safe(run_dir, tmp_path):
    far = animate(run_dir, tmp_path / "a.gif", max_frames=4)
    assert far.collision_frames == 0
    info = json.loads((run_dir / "run.json").read_text())
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "run.json").write_text(json.dumps({**info, "d_safe": 1000.0}))  # every pair is now "too close"
    close = animate(copy, tmp_path / "b.gif", max_frames=4)
    assert close.collision_frames == close.near_miss_frames == 4


def test_mp4_needs_ffmpeg(run_dir, tmp_path, capsys):
    out = tmp_path / "show.mp4"
    code = main(["animate", str(run_dir), "--out", str(out), "--max-frames", "3"])
    if animation.FFMpegWriter.isAvailable():
        assert code == 0 and out.stat().st_size > 0
    else:
        err = capsys.readouterr().err
        assert code == 2 and "ffmpeg" in err and err.count("\n") == 1 and not out.exists()


def test_bad_input_is_exit_2(run_dir, tmp_path, capsys):
    assert main(["animate", str(run_dir), "--out", str(tmp_path / "show.avi")]) == 2
    assert ".gif or .mp4" in capsys.readouterr().err
    assert main(["animate", str(tmp_path / "missing")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_frame_indices_and_nearest_distances():
    idx = frame_indices(1001, 120)
    assert len(idx) == 120 and idx[0] == 0 and idx[-1] == 1000 and np.all(np.diff(idx) > 0)
    assert list(frame_indices(5, 120)) == [0, 1, 2, 3, 4]
    p = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    assert np.allclose(nearest_distances(p, 1.0), [3.0, 3.0, 4.0])
    assert np.allclose(nearest_distances(p, 2.0), [2.0, 3.0, 2.0])  # ellipsoidal: z counts half


def test_compare_animate_links_one_gif_per_planner(tmp_path):
    out = tmp_path / "report"
    main(["compare", str(write(tmp_path, SHORT)), "--planners", "decentral", "--out", str(out), "--workers", "1",
          "--animate"])
    assert (out / "show_decentral.gif").stat().st_size > 0
    assert "[show_decentral.gif](show_decentral.gif)" in (out / "report.md").read_text()


def test_the_flat_view_follows_the_show():
    """Top view for a show spread horizontally, front (x-z) view for one drawn in a vertical plane."""
    from nbsdmpc.viz.animate import flat_view

    rng = np.random.default_rng(0)
    vertical = np.zeros((5, 10, 3))
    vertical[..., 0], vertical[..., 2] = rng.uniform(-10, 10, (5, 10)), rng.uniform(2, 16, (5, 10))
    vertical[..., 1] = rng.uniform(-0.5, 0.5, (5, 10))
    assert flat_view(vertical) == ("front", (0, 2))
    horizontal = vertical[..., [0, 2, 1]]
    assert flat_view(horizontal) == ("top", (0, 1))


def test_a_horizontal_run_is_drawn_from_the_top(run_dir, tmp_path, capsys):
    result = animate(run_dir, tmp_path / "a.gif", max_frames=3)
    assert result.view == "top"
