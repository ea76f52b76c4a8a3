"""safety.py's inputs and wording: run.json to CheckSpec, CheckSpec's own checks, the exact one-line messages,
Violation.describe, and the edge cases of the continuous-time search (ties, boundaries, single samples)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from nbsdmpc.check import safety
from nbsdmpc.check.safety import CheckSpec, Violation, check, check_run, interval_positions, run_spec
from nbsdmpc.errors import InputError
from nbsdmpc.io.trajectory import Trajectory, write_csv

from .test_safety import di_traj, spec

P = Path("runs/x/run.json")
DROP = object()  # an override that deletes the key


def valid_run(**overrides) -> dict:
    run = {"model": "double_integrator", "dt": 0.5, "d_safe": 1.5, "downwash": 2.0, "n_agents": 3,
           "workspace": {"min": [-1, -2, 0], "max": [1, 2, 3]},
           "obstacles": [{"shape": "sphere", "center": [1, 2, 3], "radius": 0.5},
                         {"shape": "cylinder", "center": [0, 0, 0], "radius": 0, "velocity": [1, -1, 0]},
                         {"shape": "sphere", "center": [0, 0, 0], "radius": 2, "path": [[5, 1, 2, 3], [7, 3, 2, 1]]}],
           "limits": {"v_max": 4, "a_max": 2.5}} | overrides
    return {k: v for k, v in run.items() if v is not DROP}


def obstacle(**overrides) -> dict:
    return {k: v for k, v in ({"shape": "sphere", "center": [0, 0, 0], "radius": 1} | overrides).items()
            if v is not DROP}


# ---------- run.json ----------


def test_run_spec_reads_every_key():
    got, n_agents = run_spec(valid_run(), P)
    assert n_agents == 3
    assert got == CheckSpec(
        model="double_integrator", dt=0.5, d_safe=1.5, downwash=2.0, workspace_min=(-1.0, -2.0, 0.0),
        workspace_max=(1.0, 2.0, 3.0), v_max=4.0, a_max=2.5,
        obstacles=({"shape": "sphere", "center": [1.0, 2.0, 3.0], "radius": 0.5, "velocity": [0.0, 0.0, 0.0]},
                   {"shape": "cylinder", "center": [0.0, 0.0, 0.0], "radius": 0.0, "velocity": [1.0, -1.0, 0.0]},
                   {"shape": "sphere", "center": [0.0, 0.0, 0.0], "radius": 2.0, "velocity": [0.0, 0.0, 0.0],
                    "path": [[5.0, 1.0, 2.0, 3.0], [7.0, 3.0, 2.0, 1.0]]}))
    assert all(isinstance(x, float) for x in got.workspace_min + got.workspace_max + (got.v_max, got.a_max))
    no_limits, _ = run_spec(valid_run(limits={"v_max": None}, workspace={"min": [0, 0, 0], "max": [0, 1, 1]}), P)
    assert no_limits.v_max is None and no_limits.a_max is None and no_limits.workspace_max == (0.0, 1.0, 1.0)
    assert run_spec(valid_run(n_agents=1), P)[1] == 1


NUMBERS = "a list of 3 numbers [x, y, z]"
BAD_RUNS = [
    (dict(model=DROP), 'key "model" missing; expected a model name string'),
    (dict(model=""), 'key "model" is ""; expected a model name string'),
    (dict(model=3), 'key "model" is 3; expected a model name string'),
    (dict(n_agents=True), 'key "n_agents" is true; expected an integer >= 1'),
    (dict(n_agents=0), 'key "n_agents" is 0; expected an integer >= 1'),
    (dict(n_agents=2.0), 'key "n_agents" is 2.0; expected an integer >= 1'),
    (dict(workspace=[1]), 'key "workspace" is [1]; expected a JSON object'),
    (dict(limits=DROP), 'key "limits" missing; expected a JSON object'),
    (dict(workspace={"min": [0, 0], "max": [1, 1, 1]}), f'key "workspace.min" is [0, 0]; expected {NUMBERS}'),
    (dict(workspace={"min": [0, 0, 0], "max": [1, 1, True]}), f'key "workspace.max" is [1, 1, true]; expected {NUMBERS}'),
    (dict(workspace={"min": [0, 0, 5], "max": [1, 1, 4]}),
     'key "workspace": min [0.0, 0.0, 5.0] exceeds max [1.0, 1.0, 4.0]; expected min <= max'),
    (dict(dt=0), 'key "dt" is 0; expected a positive number'),
    (dict(dt=True), 'key "dt" is true; expected a positive number'),
    (dict(d_safe="big"), 'key "d_safe" is "big"; expected a positive number'),
    (dict(downwash=DROP), 'key "downwash" missing; expected a positive number'),
    (dict(obstacles={}), 'key "obstacles" is {}; expected a list of obstacle objects'),
    (dict(obstacles=DROP), 'key "obstacles" missing; expected a list of obstacle objects'),
    (dict(obstacles=[3]), 'key "obstacles[0]" is 3; expected an object with shape, center, radius'),
    (dict(obstacles=[obstacle(), obstacle(shape="cube")]), 'key "obstacles[1].shape" is "cube"; expected "sphere" or "cylinder"'),
    (dict(obstacles=[obstacle(shape=DROP)]), 'key "obstacles[0].shape" missing; expected "sphere" or "cylinder"'),
    (dict(obstacles=[obstacle(center=[0, 0])]), f'key "obstacles[0].center" is [0, 0]; expected {NUMBERS}'),
    (dict(obstacles=[obstacle(velocity=[1])]), f'key "obstacles[0].velocity" is [1]; expected {NUMBERS}'),
    (dict(obstacles=[obstacle(radius=-1)]), 'key "obstacles[0].radius" is -1; expected a number >= 0'),
    (dict(obstacles=[obstacle(radius=DROP)]), 'key "obstacles[0].radius" missing; expected a number >= 0'),
    *[(dict(obstacles=[obstacle(path=rows)]),
       f'key "obstacles[0].path" is {json.dumps(rows)}; expected rows [t, x, y, z] with increasing t')
      for rows in ([], "x", [[0, 1, 2]], [[0, 1, 2, "a"]], [3], [[1, 0, 0, 0], [1, 1, 1, 1]], [[2, 0, 0, 0], [1, 0, 0, 0]])],
    (dict(limits={"v_max": -1}), 'key "limits.v_max" is -1; expected a positive number'),
    (dict(limits={"a_max": 0}), 'key "limits.a_max" is 0; expected a positive number'),
]


@pytest.mark.parametrize("overrides, message", BAD_RUNS)
def test_bad_run_json_names_file_key_and_expectation(overrides, message):
    with pytest.raises(InputError) as info:
        run_spec(valid_run(**overrides), P)
    assert str(info.value) == f"{P}: {message}"


def test_unreadable_or_malformed_run_json(tmp_path: Path):
    with pytest.raises(InputError) as info:
        safety.read_run_spec(tmp_path)  # a directory
    assert str(info.value) == f"{tmp_path}: cannot read (Is a directory); expected the run's run.json"
    bad = tmp_path / "run.json"
    bad.write_text("[1, 2]")
    with pytest.raises(InputError) as info:
        safety.read_run_spec(bad)
    assert str(info.value) == f"{bad}: top level is list; expected a JSON object"
    bad.write_text('{"a":\n')
    with pytest.raises(InputError) as info:
        safety.read_run_spec(bad)
    message = str(info.value)
    assert message.startswith(f"{bad}: not valid JSON (Expecting value: line 2") and "\n" not in message
    assert message.endswith("; expected a JSON object")


def _run_dir(tmp_path: Path, traj: Trajectory, **overrides) -> Path:
    run = valid_run(**({"dt": 1.0, "n_agents": traj.n_agents, "obstacles": []} | overrides))
    run["workspace"] = {"min": [-100, -100, -100], "max": [100, 100, 100]}
    (tmp_path / "run.json").write_text(json.dumps(run))
    write_csv(tmp_path / "trajectory.csv", traj)
    return tmp_path


def test_trajectory_csv_must_match_run_json(tmp_path: Path):
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((2, 2, 3)), dt=1.0)
    csv_path, json_path = tmp_path / "trajectory.csv", tmp_path / "run.json"
    cases = [
        (dict(n_agents=3), f'{csv_path}: column "agent": 2 agents; expected 3 (key "n_agents" of {json_path})'),
        (dict(dt=0.5), f'{csv_path}: column "t": time step 1 s; expected 0.5 s (key "dt" of {json_path})'),
        (dict(model="unicycle"), f'{csv_path}: column "heading" missing; expected header starting '
                                 f't,agent,x,y,z,vx,vy,vz,heading,speed,turn_rate for model "unicycle"'),
    ]
    for overrides, message in cases:
        with pytest.raises(InputError) as info:
            check_run(_run_dir(tmp_path, traj, **overrides))
        assert str(info.value) == message
    assert check_run(_run_dir(tmp_path, traj)).ok
    generic = Trajectory(traj.t, traj.positions, traj.velocities, np.zeros((3, 2, 0)), ())
    assert check_run(_run_dir(tmp_path, generic, model="point_mass")).ok  # no model columns to ask for


@pytest.mark.parametrize("t1", [1.0 + 5e-6, 1e-3 + 5e-9])
def test_run_json_time_step_must_match_to_a_millionth(tmp_path: Path, t1):
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    traj = Trajectory(np.array([0.0, t1]), traj.positions, traj.velocities, traj.extra, traj.extra_columns)
    with pytest.raises(InputError, match=f'column "t": time step {t1:g} s; expected {round(t1, 3):g} s'):
        check_run(_run_dir(tmp_path, traj, dt=round(t1, 3)))


@pytest.mark.parametrize("t1, dt, ok", [(1.0, 1.0, True), (1.0 + 5e-6, 1.0, False), (1e-3 + 5e-9, 1e-3, False),
                                        (1e-3 + 5e-10, 1e-3, True)])
def test_the_time_step_must_match_to_a_millionth(tmp_path: Path, t1, dt, ok):
    """rtol 1e-6 and atol 1e-9: a 5 ppm longer step is refused, a 0.5 ns longer millisecond step is not."""
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    traj = Trajectory(np.array([0.0, t1]), traj.positions, traj.velocities, traj.extra, traj.extra_columns)
    if ok:
        assert check(traj, spec("double_integrator", dt=dt)).ok
    else:
        with pytest.raises(ValueError, match=f"trajectory time step {t1:g} s differs from CheckSpec.dt {dt:g} s"):
            check(traj, spec("double_integrator", dt=dt))


def test_check_names_what_the_trajectory_lacks():
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((2, 2, 3)), dt=1.0)
    later = Trajectory(traj.t + 3.0, traj.positions, traj.velocities, traj.extra, traj.extra_columns)
    with pytest.raises(ValueError) as info:
        check(later, spec("double_integrator", dt=0.5))
    assert str(info.value) == "trajectory time step 1 s differs from CheckSpec.dt 0.5 s"
    with pytest.raises(ValueError) as info:
        check(traj, spec("unicycle"))
    assert str(info.value) == 'trajectory lacks column "heading" needed by model "unicycle"'
    bare = Trajectory(traj.t, traj.positions, traj.velocities, traj.extra[..., 1:], ("ay", "az"))
    with pytest.raises(ValueError, match='lacks column "ax"'):
        check(bare, spec("double_integrator"))
    only_x = Trajectory(traj.t, traj.positions, traj.velocities, traj.extra[..., :1], ("ax",))
    with pytest.raises(ValueError, match='lacks column "ay"'):
        check(only_x, spec("double_integrator"))


# ---------- CheckSpec from Python ----------


BAD_SPECS = [
    (dict(substeps=9), "CheckSpec.substeps must be an integer >= 10, got 9"),
    (dict(substeps=10.5), "CheckSpec.substeps must be an integer >= 10, got 10.5"),
    (dict(dt=0.0), "CheckSpec.dt must be a positive number, got 0.0"),
    (dict(d_safe=math.nan), "CheckSpec.d_safe must be a positive number, got nan"),
    (dict(downwash=math.inf), "CheckSpec.downwash must be a positive number, got inf"),
    (dict(workspace_min=(0, 0)), "CheckSpec.workspace_min and workspace_max must have 3 coordinates"),
    (dict(workspace_max=(0, 0, 0, 0)), "CheckSpec.workspace_min and workspace_max must have 3 coordinates"),
    (dict(tolerance=-1e-9), "CheckSpec.tolerance must be >= 0, got -1e-09"),
    (dict(obstacles=(obstacle(), 3)), "CheckSpec.obstacles[1].shape must be one of ('sphere', 'cylinder'), got None"),
    (dict(obstacles=(obstacle(shape="cube"),)), "CheckSpec.obstacles[0].shape must be one of ('sphere', 'cylinder'), got 'cube'"),
    *[(dict(obstacles=(bad,)), f"CheckSpec.obstacles[0] needs center [x, y, z], velocity [vx, vy, vz] and radius >= 0, got {bad}")
      for bad in (obstacle(center=DROP), obstacle(center=[0, 0]), obstacle(velocity=[0, 0]), obstacle(radius=DROP),
                  obstacle(center=[0, 0, None]), obstacle(velocity=[0, math.inf, 0]), obstacle(velocity=[0, None, 0]),
                  obstacle(radius=math.nan), obstacle(radius=-0.1))],
    *[(dict(obstacles=(obstacle(path=rows),)), f"CheckSpec.obstacles[0].path must be rows [t, x, y, z] with increasing t, got {rows}")
      for rows in ([0, 1, 2, 3], [[0, 1, 2]], np.zeros((0, 4)), [[0, 1, 2, math.nan]], [[0, 1, 2, None]],
                   [[0, 0, 0, 0], [0, 1, 1, 1]],
                   [[1, 0, 0, 0], [0, 1, 1, 1]])],
]


@pytest.mark.parametrize("overrides, message", BAD_SPECS)
def test_bad_check_spec_raises_value_error(overrides, message):
    with pytest.raises(ValueError) as info:
        spec("double_integrator", **overrides)
    assert str(info.value) == message


def test_check_spec_boundaries_are_accepted():
    ok = spec("double_integrator", substeps=10, tolerance=0.0,
              obstacles=(obstacle(radius=0), obstacle(path=[[0, 1, 2, 3]], velocity=(1, 2, 3)),
                         obstacle(path=[[0, 0, 0, 0], [0.5, 1, 1, 1]])))
    assert ok.substeps == 10 and ok.tolerance == 0.0


def test_obstacle_path_is_interpolated_and_held_outside():
    moving = safety._Obstacle.from_dict(obstacle(path=[[1, 0, 0, 0], [3, 4, -2, 6]]), "here")
    np.testing.assert_allclose(moving.centers(np.array([0.0, 1.0, 2.0, 2.5, 9.0])),
                               [[0, 0, 0], [0, 0, 0], [2, -1, 3], [3, -1.5, 4.5], [4, -2, 6]])
    drifting = safety._Obstacle.from_dict(obstacle(center=[1, 1, 1], velocity=[1, 0, -2]), "here")
    np.testing.assert_allclose(drifting.centers(np.array([0.0, 2.0])), [[1, 1, 1], [3, 1, -3]])
    resting = safety._Obstacle.from_dict(obstacle(), "here")
    np.testing.assert_array_equal(resting.velocity, [0.0, 0.0, 0.0])


# ---------- wording ----------


@pytest.mark.parametrize("violation, line", [
    (Violation("collision", (3, 17), 12.345, 4.214, 5.0),
     "collision: drones 3 and 17 at t = 12.35 s, 4.21 m apart (ellipsoidal), d_safe 5.00 m"),
    (Violation("obstacle", (2,), 1.0, -0.5, 0.0, "obstacle 1 (cylinder)"),
     "obstacle: drone 2 at t = 1.00 s, clearance -0.50 m to obstacle 1 (cylinder) (inside it)"),
    (Violation("workspace", (0,), 2.0, -3.0, -2.0, "x"), "workspace: drone 0 at t = 2.00 s, x = -3.00 m, below the minimum -2.00 m"),
    (Violation("workspace", (0,), 2.0, 4.0, 4.0, "z"), "workspace: drone 0 at t = 2.00 s, z = 4.00 m, above the maximum 4.00 m"),
    (Violation("speed", (1,), 0.5, 12.0, 10.0, "|speed|"), "speed: drone 1 at t = 0.50 s, |speed| = 12.00 m/s, v_max 10.00 m/s"),
    (Violation("acceleration", (1,), 0.5, 3.0, 2.0, "|ax|"),
     "acceleration: drone 1 at t = 0.50 s, |ax| = 3.00 m/s^2, a_max 2.00 m/s^2"),
    (Violation("continuity", (4,), 3.0, 0.0123, 1e-3),
     "continuity: drone 4 at t = 3.00 s, 0.0123 m from where the model's motion since the last sample ends"),
    (Violation("other", (1,), 0.5, 1.23456, 2.0, "x"), "other: drone 1 at t = 0.50 s, x 1.235, limit 2"),
])
def test_violation_lines(violation, line):
    assert violation.describe() == line
    assert violation.to_dict() == {"kind": violation.kind, "agents": list(violation.agents), "t": violation.t,
                                   "value": violation.value, "limit": violation.limit, "detail": violation.detail,
                                   "description": line}


# ---------- edge cases of the search ----------


def test_a_single_sample_is_checked_at_its_time():
    traj = Trajectory(np.array([0.0]), np.array([[[0.0, 0, 0], [0.5, 0, 0]]]), np.zeros((1, 2, 3)),
                      np.zeros((1, 2, 3)), ("ax", "ay", "az"))
    report = check(traj, spec("double_integrator"))
    assert report.min_separation_m == 0.5 and report.min_separation_t == 0.0 and report.min_separation_pair == (0, 1)
    assert report.to_dict()["min_separation_m"] == 0.5


def test_resting_pairs_report_their_first_moment_and_first_pair():
    """Two pairs at rest 3 m apart: the closest approach is the first pair at t = 0 (ties keep the first)."""
    traj = di_traj([[0, 0, 0], [3, 0, 0], [50, 0, 0], [53, 0, 0]], np.zeros((4, 3)), np.zeros((3, 4, 3)), dt=1.0)
    report = check(traj, spec("double_integrator"))
    assert (report.min_separation_m, report.min_separation_pair, report.min_separation_t) == (3.0, (0, 1), 0.0)


def test_an_approach_that_ends_at_the_last_sample_is_not_extrapolated():
    """Closing at 4 m/s from 10 m for 2 s: the closest approach is 2 m at the end, not beyond it."""
    traj = di_traj([[0, 0, 0], [10, 0, 0]], [[2, 0, 0], [-2, 0, 0]], np.zeros((2, 2, 3)), dt=1.0)
    report = check(traj, spec("double_integrator"))
    assert report.min_separation_m == pytest.approx(2.0, abs=1e-12) and report.min_separation_t == pytest.approx(2.0)


def test_a_collision_is_judged_against_d_safe_minus_the_tolerance():
    tol = 1e-3
    at = di_traj([[0, 0, 0], [1 - tol, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    assert check(at, spec("double_integrator", tolerance=tol)).ok  # exactly at d_safe - tol: no collision
    inside = di_traj([[0, 0, 0], [1 - 2 * tol, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    (v,) = check(inside, spec("double_integrator", tolerance=tol)).violations
    assert (v.kind, v.agents, v.value, v.limit) == ("collision", (0, 1), pytest.approx(1 - 2 * tol), 1.0)


def test_fast_diagonal_split_outside_the_nearest_pair_is_found():
    """A resting pair 1.5 m apart sets the search reach; a second pair starts on one point and flies apart
    diagonally at 6 m/s per axis: at the step's reference sub-time it is 11 m apart, so the pruning radius must
    count both drones' full displacement (2 x 5.5 m) to take it."""
    v = np.array([6.0, 6.0, 6.0])
    traj = di_traj([[0, 0, 0], [1.5, 0, 0], [40, 40, 40], [40, 40, 40]], [[0, 0, 0], [0, 0, 0], v, -v],
                   np.zeros((1, 4, 3)), dt=1.0)
    report = check(traj, spec("double_integrator"))
    assert {v.agents for v in report.violations if v.kind == "collision"} == {(2, 3)}
    assert report.min_separation_m == 0.0 and report.min_separation_t == 0.0


def test_limits_are_judged_against_the_limit_plus_the_tolerance():
    tol = 1e-6
    exact = di_traj([[0, 0, 0], [10, 0, 0]], [[2.0 + tol, 0, 0], [2.0 + tol / 2, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    assert check(exact, spec("double_integrator", v_max=2.0, tolerance=tol)).ok
    over = di_traj([[0, 0, 0], [10, 0, 0]], [[0, 2.0 + 3 * tol, 0], [0, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    (v,) = check(over, spec("double_integrator", v_max=2.0, tolerance=tol)).violations
    assert (v.kind, v.agents, v.t, v.detail, v.limit) == ("speed", (0,), 0.0, "|vy|", 2.0)


def test_double_integrator_acceleration_names_each_drone_and_axis():
    a = np.zeros((2, 3, 3))
    a[1, 0, 2], a[0, 1, 0], a[0, 2, 1] = 3.0, -2.5, 4.0
    traj = di_traj(np.array([[0, 0, 0], [20, 0, 0], [40, 0, 0]]), np.zeros((3, 3)), a, dt=0.1)
    found = sorted((v.agents, v.detail, round(v.t, 9), v.value)
                   for v in check(traj, spec("double_integrator", dt=0.1, a_max=2.0)).violations)
    assert found == [((0,), "|az|", 0.1, 3.0), ((1,), "|ax|", 0.0, 2.5), ((2,), "|ay|", 0.0, 4.0)]


def test_other_models_limit_the_speed_norm():
    traj = di_traj([[0, 0, 0], [20, 0, 0]], [[3, 4, 0], [1, 1, 1]], np.zeros((2, 2, 3)), dt=1.0)
    generic = Trajectory(traj.t, traj.positions, traj.velocities, np.zeros((3, 2, 0)), ())
    (v,) = check(generic, spec("point_mass", v_max=4.5)).violations
    assert v == Violation("speed", (0,), 0.0, 5.0, 4.5, "||v||")
    assert check(generic, spec("point_mass")).ok  # no v_max: not checked


def test_obstacle_and_workspace_boundaries():
    """Touching an obstacle's surface or the workspace's face to within the tolerance is allowed; the
    violation names the face that was crossed and the obstacle's depth."""
    tol = 1e-3
    traj = di_traj([[0, 0, 0], [20, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    touching = obstacle(center=[0, 1 - tol / 2, 0])
    assert check(traj, spec("double_integrator", tolerance=tol, obstacles=(touching,))).ok
    exact = 2.0**-10  # a clearance of exactly -tolerance is still allowed
    assert check(traj, spec("double_integrator", tolerance=exact, obstacles=(obstacle(center=[0, 1 - exact, 0]),))).ok
    deep = obstacle(center=[20, 0.25, 0], radius=1.0)
    (v,) = check(traj, spec("double_integrator", tolerance=tol, obstacles=(touching, deep))).violations
    assert (v.kind, v.agents, v.value, v.limit, v.detail) == ("obstacle", (1,), -0.75, 0.0, "obstacle 1 (sphere)")
    assert v.t == 0.0  # at rest inside it: the first moment of the deepest clearance
    face = spec("double_integrator", tolerance=tol, workspace_min=(-1.0, tol, -1.0), workspace_max=(25.0, 1.0, 1.0))
    assert check(traj, face).ok  # both drones are exactly tol below the minimum y
    below = spec("double_integrator", tolerance=tol, workspace_min=(-1.0, 2 * tol, -1.0), workspace_max=(25.0, 1.0, 1.0))
    found = [(v.kind, v.agents, v.detail, v.value, v.limit) for v in check(traj, below).violations]
    assert found == [("workspace", (i,), "y", 0.0, 2 * tol) for i in (0, 1)]


def test_a_jump_of_exactly_the_continuity_tolerance_is_allowed():
    traj = di_traj([[0, 0, 0], [20, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    moved = traj.positions.copy()
    moved[1, 0, 0] = safety.CONTINUITY_TOL_M
    assert check(Trajectory(traj.t, moved, traj.velocities, traj.extra, traj.extra_columns), spec("double_integrator")).ok


def test_generic_model_interpolates_a_cubic_exactly():
    """Positions and velocities of p(t) = t^3 - 2 t^2 + t sampled at t = 0, 1, 2: Hermite reproduces the cubic
    on each interval (the second uses the velocities at t = 1 and 2)."""
    t = np.array([0.0, 1.0, 2.0])
    p = t**3 - 2 * t**2 + t
    v = 3 * t**2 - 4 * t + 1
    zeros = np.zeros(3)
    traj = Trajectory(t, np.stack([p, zeros, zeros], -1)[:, None], np.stack([v, zeros, zeros], -1)[:, None],
                      np.zeros((3, 1, 0)), ())
    s = np.array([0.0, 0.25, 0.5, 1.0])
    for k in (0, 1):
        tk = t[k] + s
        np.testing.assert_allclose(interval_positions(traj, "point_mass", 1.0, k, s)[:, 0, 0], tk**3 - 2 * tk**2 + tk,
                                   atol=1e-12)
