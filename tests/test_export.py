"""`nbsdmpc export`: every format parsed back reproduces the run; crazyswarm pieces are C2; the safety gate."""

from __future__ import annotations

import json
import shutil
import zipfile
from io import StringIO
from pathlib import Path

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from nbsdmpc.cli import main
from nbsdmpc.io.export import (
    CRAZYSWARM_COLUMNS,
    DEFAULT_TOLERANCE,
    FIRMWARE_PIECES,
    Placement,
    exact_motion,
    fit_area,
    export,
)
from nbsdmpc.check.safety import read_run_spec
from nbsdmpc.io.trajectory import read_csv

from .conftest import TINY_DI, TINY_UNICYCLE, write


@pytest.fixture(scope="module", params=["unicycle", "double_integrator"])
def run_dir(request, tmp_path_factory) -> Path:
    """A real, checked run of two unicycles swapping places, or of four double integrators."""
    tmp = tmp_path_factory.mktemp(request.param)
    text = TINY_UNICYCLE if request.param == "unicycle" else TINY_DI
    out = tmp / "run"
    code = main(["run", str(write(tmp, text)), "--planner", "decentral", "--workers", "1", "--out", str(out)])
    assert code == 0
    return out


LOOSE = {"min_distance": 1e-3, "max_velocity_xy": 1e3, "max_velocity_z": 1e3, "max_acceleration": 1e3,
         "max_altitude": 1e3}  # limits no test run breaks, where the limits are not what is tested


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "run"
    shutil.copytree(run_dir, target, ignore=shutil.ignore_patterns("export"))
    return target


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("nbsdmpc: error: ") and err.count("\n") == 1, err
    return err


def test_csv_reproduces_the_samples(run_dir, tmp_path):
    result = export(run_dir, "csv", tmp_path / "csv")
    traj = read_csv(run_dir / "trajectory.csv")
    files = sorted((tmp_path / "csv").glob("drone_*.csv"))
    assert sorted(f.name for f in (tmp_path / "csv").iterdir()) == [f.name for f in files] + ["manifest.json"]
    assert [f.name for f in files] == [f"drone_{i:03d}.csv" for i in range(traj.n_agents)]
    for i, f in enumerate(files):
        assert f.read_text().splitlines()[0] == "t,x,y,z,vx,vy,vz"
        table = np.loadtxt(f, delimiter=",", skiprows=1)
        assert np.allclose(table[:, 0], traj.t)
        assert np.abs(table[:, 1:4] - traj.positions[:, i]).max() <= result.max_error_m + 1e-12
        assert np.allclose(table[:, 4:7], traj.velocities[:, i], rtol=1e-9, atol=1e-9)
    assert result.max_error_m < 1e-6


def test_skybrush_zip_reproduces_the_samples_within_1_mm(run_dir, tmp_path):
    out = tmp_path / "show.zip"
    result = export(run_dir, "skybrush-csv", out, limits=LOOSE)
    traj = read_csv(run_dir / "trajectory.csv")
    with zipfile.ZipFile(out) as archive:
        names = sorted(archive.namelist())
        assert len(names) == traj.n_agents
        for i, name in enumerate(names):
            text = archive.read(name).decode()
            assert text.splitlines()[0] == "Time_msec,x_m,y_m,z_m,Red,Green,Blue"
            table = np.loadtxt(StringIO(text), delimiter=",", skiprows=1)
            assert np.array_equal(table[:, 0], np.round(traj.t * 1000))
            error = np.linalg.norm(table[:, 1:4] - traj.positions[:, i], axis=1).max()
            assert error <= result.max_error_m + 1e-9
            colors = table[:, 4:7]
            assert np.all((colors >= 0) & (colors <= 255) & (colors == np.round(colors)))
    assert result.max_error_m <= 0.0005 * np.sqrt(3) + 1e-12


def _pieces(path: Path) -> np.ndarray:
    """(M, 33) rows of a Crazyswarm CSV, header checked."""
    assert path.read_text().splitlines()[0] == ",".join(CRAZYSWARM_COLUMNS)
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _evaluate(rows: np.ndarray, t: np.ndarray, derivative: int = 0) -> np.ndarray:
    """(len(t), 3) x, y, z (or a derivative) of Crazyswarm rows at global times, by numpy's polyval."""
    ends = np.cumsum(rows[:, 0])
    piece = np.minimum(np.searchsorted(ends, t, side="right"), len(rows) - 1)
    local = t - (ends[piece] - rows[piece, 0])
    out = np.empty((len(t), 3))
    for axis in range(3):
        for j in np.unique(piece):
            c = P.polyder(rows[j, 1 + 8 * axis: 9 + 8 * axis], derivative) if derivative else rows[j, 1 + 8 * axis: 9 + 8 * axis]
            out[piece == j, axis] = P.polyval(local[piece == j], c)
    return out


def test_crazyswarm_reproduces_the_motion_within_its_stated_error(run_dir, tmp_path):
    result = export(run_dir, "crazyswarm", tmp_path / "cf", tolerance=0.05)
    traj = read_csv(run_dir / "trajectory.csv")
    spec, _ = read_run_spec(run_dir / "run.json")
    assert result.max_error_m <= 0.05 and result.pieces >= 1
    t_dense, p_dense = exact_motion(traj, spec, Placement(), 7)  # times the fit neither saw nor measured
    for i in range(traj.n_agents):
        rows = _pieces(tmp_path / "cf" / f"drone_{i:03d}.csv")
        assert len(rows) == result.pieces
        assert np.isclose(rows[:, 0].sum(), traj.t[-1])
        assert np.all(rows[:, 25:] == 0.0)  # yaw held at 0
        samples = np.linalg.norm(_evaluate(rows, traj.t) - traj.positions[:, i], axis=1)
        assert samples.max() <= result.max_error_m + 1e-9
        dense = np.linalg.norm(_evaluate(rows, t_dense) - p_dense[:, i], axis=1)
        assert dense.max() <= 1.5 * result.max_error_m + 1e-9  # between the measured times it stays close
        assert np.allclose(_evaluate(rows, traj.t[:1], 1)[0], traj.velocities[0, i], atol=1e-6)


def _all_pieces(out: Path, drone: str) -> np.ndarray:
    """A drone's rows over every upload of a (possibly split) Crazyswarm export, in order."""
    parts = sorted(out.glob("part_*")) or [out]
    return np.vstack([_pieces(part / f"{drone}.csv") for part in parts])


def test_crazyswarm_pieces_are_continuous_at_their_joints(run_dir, tmp_path):
    export(run_dir, "crazyswarm", tmp_path / "cf", tolerance=0.002, split=True)  # tight: many pieces, many joints
    rows = _all_pieces(tmp_path / "cf", "drone_001")
    assert len(rows) >= 3
    for j in range(len(rows) - 1):
        for axis in range(3):
            left, right = rows[j, 1 + 8 * axis: 9 + 8 * axis], rows[j + 1, 1 + 8 * axis: 9 + 8 * axis]
            for order, tol in ((0, 1e-6), (1, 1e-5), (2, 1e-4)):
                end = P.polyval(rows[j, 0], P.polyder(left, order) if order else left)
                start = P.polyval(0.0, P.polyder(right, order) if order else right)
                assert abs(end - start) <= tol * max(1.0, abs(end)), (j, axis, order, end, start)


def test_crazyswarm_above_the_firmware_limit_is_refused_or_split(run_dir, tmp_path, capsys):
    """More pieces than the firmware holds: exit 2 naming the drones and the count, nothing written; with
    --split, uploads of at most FIRMWARE_PIECES pieces whose start times chain and which together fly the
    same motion; the manifest lists them."""
    traj = read_csv(run_dir / "trajectory.csv")
    steps = len(traj.t) - 1
    out = tmp_path / "cf"
    if steps // 2 <= FIRMWARE_PIECES:
        pytest.skip("this run is too short to need more pieces than the firmware holds")
    args = ["export", str(run_dir), "--format", "crazyswarm", "--tolerance", "1e-7", "--out", str(out)]
    assert main(args) == 2
    err = _one_line_error(capsys)
    assert f"needs {steps // 2} pieces" in err and f"the {FIRMWARE_PIECES} the Crazyflie firmware holds" in err
    assert "drone_000 to drone_001" in err and "--split" in err and not out.exists()
    assert main(args + ["--split"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    parts = sorted(out.glob("part_*"))
    assert [p["dir"] for p in manifest["parts"]] == [p.name for p in parts] and len(parts) >= 2
    assert manifest["pieces_per_drone"] == steps // 2  # it tried the most pieces it allows
    assert any("exceeds the tolerance" in w for w in manifest["warnings"])  # 0.1 um is out of reach
    for i in range(traj.n_agents):
        chunks = [_pieces(p / f"drone_{i:03d}.csv") for p in parts]
        assert all(len(c) <= FIRMWARE_PIECES for c in chunks)
        starts = np.cumsum([0.0] + [c[:, 0].sum() for c in chunks[:-1]])
        assert np.allclose(starts, [p["start_s"] for p in manifest["parts"]])
        rows = np.vstack(chunks)
        assert np.abs(_evaluate(rows, traj.t) - traj.positions[:, i]).max() <= manifest["max_position_error_m"] + 1e-9


def test_manifest_records_what_was_written(run_dir, tmp_path):
    area = (0.0, 0.0, 0.0, 4.0, 3.0, 2.0)
    for fmt, out in (("csv", tmp_path / "csv"), ("skybrush-csv", tmp_path / "show.zip"), ("crazyswarm", tmp_path / "cf")):
        result = export(run_dir, fmt, out, area=area, d_safe=1e-3, limits=LOOSE if fmt == "skybrush-csv" else None)
        path = out / "manifest.json" if fmt != "skybrush-csv" else tmp_path / "show.manifest.json"
        assert result.manifest == path
        manifest = json.loads(path.read_text())
        assert manifest["format"] == fmt and manifest["drones"] == result.files
        assert manifest["placement"]["scale"] == result.placement.scale
        assert manifest["placement"]["offset_m"] == list(result.placement.offset)
        assert manifest["checked_min_distance_m"] == result.min_separation_m
        assert manifest["max_position_error_m"] == result.max_error_m
        assert manifest["pieces_per_drone"] == result.pieces and manifest["parts"] == []


def test_crazyswarm_fit_stays_inside_the_area(run_dir, tmp_path):
    """The show is placed in the area shrunk by the fit tolerance, so the fitted polynomials, which stray
    from the motion by at most the tolerance, never leave the area (the floor included)."""
    area = (0.0, 0.0, 0.0, 4.0, 3.0, 2.0)
    result = export(run_dir, "crazyswarm", tmp_path / "cf", area=area, d_safe=1e-3, tolerance=0.05, split=True)
    t = np.linspace(0.0, float(read_csv(run_dir / "trajectory.csv").t[-1]), 2000)
    for i in range(result.files):
        p = _evaluate(_all_pieces(tmp_path / "cf", f"drone_{i:03d}"), t)
        assert np.all(p >= np.array(area[:3]) - 1e-9) and np.all(p <= np.array(area[3:]) + 1e-9)


def test_default_fit_tolerance_scales_with_the_show(run_dir, tmp_path):
    """Shrunk into a small area, the default tolerance shrinks by the same factor; unscaled it is 5 cm."""
    area = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
    small = export(run_dir, "crazyswarm", tmp_path / "small", area=area, d_safe=1e-3, split=True)
    manifest = json.loads((tmp_path / "small" / "manifest.json").read_text())
    shrink = fit_area(read_csv(run_dir / "trajectory.csv").positions, area).scale
    assert shrink < 1 and np.isclose(manifest["fit_tolerance_m"], DEFAULT_TOLERANCE * shrink)
    assert small.max_error_m <= manifest["fit_tolerance_m"]
    export(run_dir, "crazyswarm", tmp_path / "full", split=True)
    assert json.loads((tmp_path / "full" / "manifest.json").read_text())["fit_tolerance_m"] == DEFAULT_TOLERANCE


def test_area_scales_and_offsets_the_show(run_dir, tmp_path):
    area = (0.0, 0.0, 0.0, 4.0, 3.0, 2.0)
    result = export(run_dir, "csv", tmp_path / "csv", area=area, d_safe=1e-3)
    traj = read_csv(run_dir / "trajectory.csv")
    s, offset = result.placement.scale, np.array(result.placement.offset)
    report = json.loads((run_dir / "safety.json").read_text())
    assert np.isclose(result.min_separation_m, s * report["min_separation_m"])
    for i, f in enumerate(sorted((tmp_path / "csv").glob("drone_*.csv"))):
        table = np.loadtxt(f, delimiter=",", skiprows=1)
        assert np.all(table[:, 1:4] >= np.array(area[:3]) - 1e-9) and np.all(table[:, 1:4] <= np.array(area[3:]) + 1e-9)
        assert np.allclose(table[:, 1:4], s * traj.positions[:, i] + offset)
        assert np.allclose(table[:, 4:7], s * traj.velocities[:, i])


def test_refuses_a_show_closer_than_d_safe_unless_forced(run_dir, tmp_path, capsys):
    run = _copy(run_dir, tmp_path)
    info = json.loads((run / "run.json").read_text())
    info["d_safe"] = 1000.0  # the same flight judged for drones needing 1 km: it is now unsafe
    (run / "run.json").write_text(json.dumps(info))
    out = tmp_path / "out.zip"
    assert main(["export", str(run), "--format", "skybrush-csv", "--out", str(out)]) == 2
    assert "refusing" in _one_line_error(capsys) and not out.exists()
    assert not list(tmp_path.glob(".out.zip*"))  # nothing half-written
    assert main(["export", str(run), "--format", "skybrush-csv", "--out", str(out), "--force"]) == 0
    assert out.is_file() and "--force" in capsys.readouterr().err
    # scaled down into a small area, the real distance shrinks too
    assert main(["export", str(run_dir), "--format", "csv", "--out", str(tmp_path / "c"),
                 "--area", "0,0,0,0.1,0.1,0.1"]) == 2
    assert "after scaling" in _one_line_error(capsys)


def test_bad_input_is_exit_2_and_one_line(run_dir, tmp_path, capsys):
    assert main(["export", str(run_dir), "--format", "kml"]) == 2
    assert "csv, skybrush-csv, crazyswarm" in _one_line_error(capsys)
    assert main(["export", str(tmp_path / "missing"), "--format", "csv"]) == 2
    assert "not a run directory" in _one_line_error(capsys)
    assert main(["export", str(run_dir), "--format", "csv", "--area", "0,0,0,1,1"]) == 2
    _one_line_error(capsys)
    assert main(["export", str(run_dir), "--format", "csv", "--area", "0,0,0,-1,1,1"]) == 2
    assert "--area" in _one_line_error(capsys)
    assert main(["export", str(run_dir), "--format", "crazyswarm", "--tolerance", "-1"]) == 2
    _one_line_error(capsys)
    (tmp_path / "file.txt").write_text("mine\n")
    assert main(["export", str(run_dir), "--format", "csv", "--out", str(tmp_path / "file.txt")]) == 2
    assert "not a directory" in _one_line_error(capsys) and (tmp_path / "file.txt").read_text() == "mine\n"
    assert main(["export", str(run_dir), "--format", "skybrush-csv", "--out", str(tmp_path)]) == 2
    assert ".zip" in _one_line_error(capsys)


def test_export_replaces_an_old_export_atomically(run_dir, tmp_path, capsys):
    out = tmp_path / "cf"
    out.mkdir()
    (out / "stale.csv").write_text("old\n")
    assert main(["export", str(run_dir), "--format", "crazyswarm", "--out", str(out)]) == 0
    assert "max position error" in capsys.readouterr().out
    assert not (out / "stale.csv").exists() and (out / "drone_000.csv").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cf"]  # no temp directories left


def test_an_interrupted_run_is_exported_with_a_warning(run_dir, tmp_path):
    run = _copy(run_dir, tmp_path)
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "complete": False}))
    result = export(run, "csv", tmp_path / "csv")
    assert any("interrupted" in w for w in result.warnings)
    assert not export(run_dir, "csv", tmp_path / "csv2").warnings


def test_skybrush_limits_are_checked_before_writing(run_dir, tmp_path, capsys):
    """Skybrush Studio's default limits (3 m apart, 8 m/s horizontal, 2 m/s vertical, 4 m/s^2, 150 m): a show
    that breaks one is exit 2 naming the limit, the drones and the time, nothing written; --limits for the
    drones that fly it, or --force (warnings, recorded in the manifest)."""
    from nbsdmpc.io.export import SKYBRUSH_LIMITS, limit_violations

    traj = read_csv(run_dir / "trajectory.csv")
    broken = limit_violations(traj.t, traj.positions, traj.velocities, SKYBRUSH_LIMITS)
    assert broken, "the test runs break Skybrush's defaults (drones 2 m or 10 m/s)"
    out = tmp_path / "show.zip"
    args = ["export", str(run_dir), "--format", "skybrush-csv", "--out", str(out)]
    assert main(args) == 2
    err = _one_line_error(capsys)
    assert "Skybrush Studio's safety check would flag this show: " + broken[0] in err and not out.exists()
    loose = ",".join(f"{k}={v:g}" for k, v in LOOSE.items())
    assert main(args + ["--limits", loose]) == 0 and out.is_file()
    manifest = json.loads((tmp_path / "show.manifest.json").read_text())
    assert manifest["limits"] == LOOSE and manifest["warnings"] == [w for w in manifest["warnings"] if "limit" not in w]
    assert main(args + ["--force"]) == 0
    capsys.readouterr()
    manifest = json.loads((tmp_path / "show.manifest.json").read_text())
    assert [w for w in manifest["warnings"] if "--force" in w] == [f"skybrush-csv: {b}; exported because of --force" for b in broken]
    assert main(args + ["--limits", "min_dist=1"]) == 2
    assert 'did you mean "min_distance"' in _one_line_error(capsys)


def test_limit_violations_name_the_worst_breach():
    from nbsdmpc.io.export import SKYBRUSH_LIMITS, limit_violations

    t = np.arange(4) * 0.5
    p = np.zeros((4, 3, 3))
    p[:, 1, 0], p[:, 2, 0] = 10.0, 20.0
    p[2, 2, 0] = 11.5  # drone_002 comes within 1.5 m of drone_001 at t = 1 s
    v = np.zeros((4, 3, 3))
    v[3, 0, 2] = 2.5  # climbs at 2.5 m/s at t = 1.5 s (and so accelerates 5 m/s^2 over the last interval)
    out = limit_violations(t, p, v, SKYBRUSH_LIMITS)
    assert out[0] == "min_distance: drone_001 and drone_002 are 1.5 m apart at t = 1 s (limit 3 m)"
    assert "max_velocity_z: drone_000 reaches 2.5 m/s at t = 1.5 s (limit 2 m/s)" in out
    assert "max_acceleration: drone_000 reaches 5 m/s^2 at t = 1 s (limit 4 m/s^2)" in out
    assert len(out) == 3
