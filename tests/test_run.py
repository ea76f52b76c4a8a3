"""End to end: a scenario file through decentralized MPC to a checked run directory."""

import json

import numpy as np
import pytest

from nbsdmpc.check.safety import check_run
from nbsdmpc.cli import main
from nbsdmpc.io import rundir
from nbsdmpc.io.trajectory import read_csv, write_csv
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate

from .conftest import TINY_DI, TINY_UNICYCLE, write

SINGLE_UNICYCLE = TINY_UNICYCLE.replace("count = 2", "count = 1").replace(
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[[-20.0, -10.0, 100.0]]").replace(
    "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[25.0, 30.0, 100.0]]").replace("duration = 12.0", "duration = 25.0")


def test_single_unicycle_reaches_target_within_limits(tmp_path):
    sc = scenario.load(write(tmp_path, SINGLE_UNICYCLE))
    result = simulate(sc, make_planner("decentral"), progress=False)
    model = sc.make_model()
    assert np.linalg.norm(result.positions[-1, 0] - [25.0, 30.0, 100.0]) < 0.05
    u = result.inputs[:, 0]
    lb, ub = model.u_bounds
    assert np.all(u >= lb - 1e-9) and np.all(u <= ub + 1e-9)
    assert np.all(np.abs(np.diff(u[:, 0])) <= model.limits["dv_max"] + 1e-6)
    assert np.abs(u[0, 0]) <= model.limits["dv_max"] + 1e-6  # from rest
    assert np.all(np.abs(u[:, 0] * u[:, 1]) <= model.lateral_accel_max + 1e-6)


def test_single_double_integrator_reaches_goal_within_limits(tmp_path):
    text = TINY_DI.replace("count = 4", "count = 1")
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner("decentral"), progress=False)
    goal = result.references[-1, 0]
    assert np.linalg.norm(result.positions[-1, 0] - goal) < sc.goal_tolerance
    assert np.abs(result.inputs).max() <= 1.0 + 1e-9
    assert np.abs(result.states[:, :, 3:]).max() <= 2.0 + 1e-6


def run_cli(path, out, *extra):
    return main(["run", str(path), "--planner", "decentral", "--out", str(out), *extra])


def test_run_directory_contract_and_check_agree(tiny_unicycle, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli(tiny_unicycle, out) == 0
    info = json.loads((out / "run.json").read_text())
    for key in ("scenario", "planner", "model", "dt", "d_safe", "downwash", "n_agents", "seed", "versions",
                "metrics"):
        assert key in info
    assert info["planner"] == "decentral" and info["n_agents"] == 2 and info["downwash"] == 1.0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("energy_kj", "tracking_error_m", "collision_rate_pct", "min_separation_m",
                "compute_time_per_step_s", "compute_time_per_agent_ms", "path_length_m", "mission_time_s",
                "success", "solver_failures"):
        assert key in metrics
    assert metrics == info["metrics"] and metrics["success"] is True
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("t,agent,x,y,z,vx,vy,vz")
    traj = read_csv(out / "trajectory.csv")
    assert traj.n_agents == 2 and traj.n_steps == 120 and traj.t[0] == 0.0
    report = check_run(out)
    assert report.min_separation_m == pytest.approx(metrics["min_separation_m"])
    assert report.collision_rate_pct == metrics["collision_rate_pct"] == 0.0
    assert main(["check", str(out)]) == 0
    # the drones really swapped: each ends near the other's start
    assert np.linalg.norm(traj.positions[-1] - [[20, 0, 100], [-20, 0, 100]], axis=1).max() < 1.0


def test_check_finds_planted_collision(tiny_unicycle, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli(tiny_unicycle, out, "--steps", "20") in (0, 1)
    traj = read_csv(out / "trajectory.csv")
    positions = traj.positions.copy()
    positions[10, 1] = positions[10, 0] + [1.0, 0.0, 0.0]  # drone 1 teleported next to drone 0
    write_csv(out / "trajectory.csv", type(traj)(traj.t, positions, traj.velocities, traj.extra, traj.extra_columns))
    capsys.readouterr()
    assert main(["check", str(out)]) == 1
    text = capsys.readouterr().out
    assert "collision: drones 0 and 1" in text


def test_same_seed_same_trajectory_and_serial_equals_processes(tiny_di, tmp_path):
    outs = [tmp_path / name for name in ("a", "b", "c")]
    run_cli(tiny_di, outs[0], "--workers", "1")
    run_cli(tiny_di, outs[1], "--workers", "1")
    run_cli(tiny_di, outs[2], "--workers", "2")
    a, b, c = ((o / "trajectory.csv").read_text() for o in outs)
    assert a == b
    assert a == c


def test_interrupted_run_keeps_finished_steps(tiny_unicycle, tmp_path):
    sc = scenario.load(tiny_unicycle)

    class Interrupting:
        name = "decentral"

        def __init__(self):
            self.inner = make_planner("decentral")

        def reset(self, *args):
            self.inner.reset(*args)

        def step(self, k, x, u):
            if k == 7:
                raise KeyboardInterrupt
            return self.inner.step(k, x, u)

        def close(self):
            self.inner.close()

    result = simulate(sc, Interrupting(), progress=False)
    assert not result.complete and len(result.t) == 8
    values, report = rundir.write(result, tmp_path / "partial")
    assert values["complete"] is False and values["success"] is False and values["steps"] == 7
    assert read_csv(tmp_path / "partial" / "trajectory.csv").n_steps == 7


def test_solver_failures_fall_back_and_are_counted(tiny_unicycle, tmp_path):
    """Ipopt stopped after one iteration fails every solve: the run still completes on the fallback."""
    text = tiny_unicycle.read_text().replace("[planner.decentral]\nworkers = 1",
                                             "[planner.decentral]\nworkers = 1\nmax_iter = 1\nsolver = \"ipopt\"")
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner("decentral"), progress=False, n_steps=30)
    assert result.complete and len(result.t) == 31
    failures = sum(i.solver_failures for i in result.infos)
    assert failures >= 30  # both drones fail (almost) every step
    values, _ = rundir.write(result, tmp_path / "out")
    assert values["solver_failures"] == failures
    assert np.all(np.isfinite(result.positions))


def test_centralized_mpc_crossing_is_safe(tmp_path):
    from .test_bargaining import CROSSING
    out = tmp_path / "central"
    assert main(["run", str(write(tmp_path, CROSSING)), "--planner", "central", "--out", str(out)]) == 0
    report = check_run(out)
    assert report.ok and report.min_separation_m >= 5.0
