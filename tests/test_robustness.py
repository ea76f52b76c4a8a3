"""Wind, faults and solver faults: the plant is disturbed, drones drop out, links lose messages, solvers
fail; the run keeps going, counts what happened, and the checker still sees the true motion."""

import dataclasses
import itertools
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nbsdmpc.check.safety import check_run, interval_positions
from nbsdmpc.io import rundir
from nbsdmpc.io.trajectory import read_csv
from nbsdmpc.models import make_model
from nbsdmpc.ocp.gn_sqp import GaussNewtonSQP
from nbsdmpc.ocp.local import LocalOCP
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.problem.disturbance import Wind, WindField
from nbsdmpc.problem.faults import Faults, Links
from nbsdmpc.sim.closed_loop import simulate

from .conftest import TINY_UNICYCLE, write

WINDY = TINY_UNICYCLE + "\n[wind]\nspeed = [3.0, -1.0, 0.0]\ngust = 1.0\ngust_time = 1.0\nmax = 5.0\n"
THREE = TINY_UNICYCLE.replace("count = 2", "count = 3").replace(
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0], [0.0, 20.0, 100.0]]"
).replace("[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0], [0.0, -20.0, 100.0]]")


def test_wind_is_seeded_capped_and_level_for_the_unicycle():
    wind = Wind(speed=(3.0, 1.0, 0.0), gust=2.0, gust_time=1.0, max=5.0)
    a = np.array([WindField(wind, 0.1, 4, 7, planar=True).next() for _ in range(1)])
    fa, fb, fc = (WindField(wind, 0.1, 4, seed, planar=True) for seed in (7, 7, 8))
    wa = np.array([fa.next() for _ in range(2000)])
    wb = np.array([fb.next() for _ in range(2000)])
    wc = np.array([fc.next() for _ in range(2000)])
    np.testing.assert_array_equal(wa, wb)
    np.testing.assert_array_equal(wa[0], a[0])
    assert not np.allclose(wa, wc)
    speed = np.linalg.norm(wa, axis=2)
    assert speed.max() <= 5.0 + 1e-9 and speed.max() > 4.9  # gusts reach the cap
    assert np.all(wa[..., 2] == 0.0)
    assert abs(wa[..., 0].mean() - 3.0) < 0.5  # mean wind (the cap pulls it down a little)
    lag = np.corrcoef(wa[1:, 0, 1], wa[:-1, 0, 1])[0, 1]
    assert lag > 0.8  # band-limited: correlated from step to step (phi = exp(-0.1) = 0.9)


def test_windy_run_is_reconstructed_exactly_by_the_checker(tmp_path):
    sc = scenario.load(write(tmp_path, WINDY))
    result = simulate(sc, make_planner("decentral"), progress=False, n_steps=25)
    assert result.winds.shape == (25, 2, 3) and np.abs(result.winds).max() > 0.5
    values, report = rundir.write(result, tmp_path / "run")
    traj = read_csv(tmp_path / "run" / "trajectory.csv")
    for k in range(traj.n_steps):  # the checker's motion over each step ends where the plant ended
        end = interval_positions(traj, "unicycle", sc.dt, k, np.array([sc.dt]))[0]
        np.testing.assert_allclose(end, traj.positions[k + 1], atol=1e-6)
    assert values["wind_speed_max_m_s"] <= 5.0 and check_run(tmp_path / "run").ok == report.ok


@pytest.mark.parametrize("planner", ["decentral", "nbs"])
def test_wind_estimate_learns_the_wind_and_tracks_better(tmp_path, planner):
    """One drone holding its slot in a steady 4 m/s wind: the estimate converges to the wind, and
    predicting with it cuts the tracking error."""
    text = TINY_UNICYCLE.replace("count = 2", "count = 1").replace(
        "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[[0.0, 0.0, 100.0]]").replace(
        "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[10.0, 0.0, 100.0]]") + "\n[wind]\nspeed = [0.0, 4.0, 0.0]\n"
    sc = scenario.load(write(tmp_path, text))

    class Spy:  # records the fleet's wind estimate after every step
        def __init__(self, inner):
            self.inner, self.name, self.drift = inner, inner.name, None

        def reset(self, *args):
            self.inner.reset(*args)

        def step(self, k, x, u):
            out = self.inner.step(k, x, u)
            self.drift = self.inner.fleet.drift.copy()
            return out

        def close(self):
            self.inner.close()

    errors = {}
    for estimate in (False, True):
        spy = Spy(make_planner(planner, wind_estimate=estimate, workers=1))
        result = simulate(sc, spy, progress=False, n_steps=80)
        errors[estimate] = float(np.linalg.norm(result.positions - result.references, axis=2)[60:].mean())
    np.testing.assert_allclose(spy.drift[0], [0.0, 4.0, 0.0], atol=0.2)
    assert errors[True] < 0.5 * errors[False], errors


def test_dropped_drone_brakes_and_hovers_and_leaves_the_metrics(tmp_path):
    text = THREE + "\n[faults]\ndropout = [{ agent = 2, at = 1.0 }]\n"
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner("decentral"), progress=False)
    speed = np.linalg.norm(result.velocities[:, 2], axis=1)
    assert speed[30:].max() < 1e-9  # stopped within the braking distance and stays put
    np.testing.assert_allclose(result.positions[-1, 2], result.positions[30, 2])
    assert result.active[:10, 2].all() and not result.active[10:, 2].any()
    values, report = rundir.write(result, tmp_path / "run")
    assert values["dropped_drones"] == 1 and report.ok  # the others avoided the hovering drone
    assert values["mission_time_s"] is not None  # the two flying drones arrived; the dropped one is not counted


def test_links_lose_messages_and_shift_the_last_received_plan():
    n, H = 3, 4
    links = Links(Faults(comm_loss=1.0, stale_after=1), n, H, seed=0)
    plan = np.arange(n * (H + 1) * 3, dtype=float).reshape(n, H + 1, 3)
    nb = [np.array([1, 2]), np.array([0, 2]), np.array([0, 1])]
    links.exchange(plan, nb)  # the first exchange always arrives
    assert links.age.max() == 0
    np.testing.assert_array_equal(links.seen(0, nb[0], plan), plan[[1, 2]])
    for step in range(1, 3):  # then everything is lost
        links.exchange(plan + 100 * step, nb)
    assert np.all(links.age[~np.eye(n, dtype=bool)] == 2)
    seen = links.seen(0, np.array([1]), plan + 200)[0]
    stale = np.concatenate([plan[1, 2:], plan[1, -1:], plan[1, -1:]])  # shifted by its age 2, end held
    np.testing.assert_array_equal(seen, stale + (plan[1, 0] + 200 - stale[0]))  # from the measured position
    assert links.stale(0, np.array([1, 2])).all()
    assert links.log[-1][:2] == (2.0, 2) and links.log[-1][2] == 100.0


def test_comm_loss_run_logs_age_of_information(tmp_path):
    sc = scenario.load(write(tmp_path, THREE + "\n[faults]\ncomm_loss = 0.3\n"))
    result = simulate(sc, make_planner("decentral"), progress=False, n_steps=40)
    values, _ = rundir.write(result, tmp_path / "run")
    assert 15 < values["messages_lost_pct"] < 45
    assert values["info_age_mean_steps"] > 0.1 and values["info_age_max_steps"] >= 2
    rows = (tmp_path / "run" / "comm.csv").read_text().splitlines()
    assert rows[0] == "step,info_age_mean_steps,info_age_max_steps,lost_pct" and len(rows) == 41
    assert json.loads((tmp_path / "run" / "run.json").read_text())["faults"]["comm_loss"] == 0.3


# ---------------------------------------------------------------- solver faults

class FaultySolver:
    """A real solver (Ipopt of a LocalOCP, or GN-SQP's QPs), made to raise or return NaN on chosen calls
    (counted by `calls`, shared by the QPs of one GN-SQP)."""

    def __init__(self, solver, faults: dict[int, str], calls):
        self.solver, self.faults, self.calls = solver, faults, calls

    def __call__(self, **kwargs):
        kind = self.faults.get(next(self.calls))
        if kind == "raise":
            raise RuntimeError("injected: Error in Function::call for 'local_ocp' [IpoptInterface]")
        out = self.solver(**kwargs)
        if kind == "nan":
            out = dict(out, x=np.full(np.asarray(out["x"]).shape, np.nan))
        return out

    def stats(self):
        return self.solver.stats()


@pytest.mark.parametrize("planner", ["decentral", "nbs"])
@pytest.mark.parametrize("solver", ["gn-sqp", "ipopt"])
def test_injected_solver_faults_fall_back_and_are_counted(tiny_unicycle, tmp_path, monkeypatch, planner, solver):
    calls = {c: ("raise", "nan")[c % 2] for c in range(16, 40)}  # mid-run, every solve of several steps
    owner = LocalOCP if solver == "ipopt" else GaussNewtonSQP  # Ipopt, or GN-SQP's QPs
    original = owner.__init__

    def faulty_init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        counter = itertools.count(1)
        for holder in [self] if solver == "ipopt" else self.qps.values():
            holder.solver = FaultySolver(holder.solver, calls, counter)

    monkeypatch.setattr(owner, "__init__", faulty_init)
    sc = scenario.load(tiny_unicycle)
    result = simulate(sc, make_planner(planner, workers=1, solver=solver), progress=False, n_steps=15)
    assert result.complete and len(result.t) == 16 and np.all(np.isfinite(result.positions))
    values, _ = rundir.write(result, tmp_path / "run")
    assert values["failed_local_solves"] >= 10
    assert values["solver_failures"] >= 1  # whole steps failed: the fallback flew and was counted


def test_nan_planner_output_brakes_and_is_counted(tiny_unicycle, tmp_path):
    inner = make_planner("decentral")

    class NaNAtStep3:
        name = "decentral"
        reset, close = inner.reset, inner.close

        def step(self, k, x, u):
            out, info = inner.step(k, x, u)
            return (np.full_like(out, np.nan) if k == 3 else out), info

    result = simulate(scenario.load(tiny_unicycle), NaNAtStep3(), progress=False, n_steps=10)
    assert result.invalid_inputs == 2 and result.complete
    model = make_model("unicycle", 0.1, dict(scenario.load(tiny_unicycle).limits))
    np.testing.assert_allclose(result.inputs[3], model.brake(result.states[3], result.inputs[2]))


def test_sigterm_leaves_a_directory_that_check_reads(tmp_path):
    # long enough not to finish; codegen off, or its compile (auto: a long run) could take the 8 s
    path = write(tmp_path, TINY_UNICYCLE.replace("duration = 12.0", "duration = 3000.0")
                 .replace("[planner.decentral]", '[planner.decentral]\ncodegen = "off"'))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "nbsdmpc", "run", str(path), "--planner", "decentral",
                             "--out", str(out), "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    time.sleep(8.0)  # imports, then some steps
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "interrupted after" in err
    assert check_run(out).min_separation_m > 0
    done = subprocess.run([sys.executable, "-m", "nbsdmpc", "check", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout


def test_faults_table_is_validated(tmp_path):
    from nbsdmpc.errors import InputError
    for table, fragment in [("dropout = [{ agent = 5, at = 1.0 }]", "faults.dropout[0].agent"),
                            ("comm_loss = 1.5", "faults.comm_loss"), ("stale_after = -1", "faults.stale_after"),
                            ("dropout = [{ agent = 0, when = 1.0 }]", "faults.dropout[0].when: unknown key")]:
        with pytest.raises(InputError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
            scenario.load(write(tmp_path, TINY_UNICYCLE + f"\n[faults]\n{table}\n"))
    assert dataclasses.asdict(scenario.load(write(tmp_path, TINY_UNICYCLE)).faults)["comm_loss"] == 0.0


# ---------------------------------------------------------------- obstacles on scripted paths

PATH_OBSTACLE = {"shape": "sphere", "center": [-2.0, 0.0, 1.5], "radius": 0.3, "velocity": [0.0, 0.0, 0.0],
                 "path": [[0.0, -2.0, 0.0, 1.5], [2.0, 2.0, 0.0, 1.5]]}


def test_checker_finds_a_drone_hit_by_an_obstacle_on_its_path():
    from nbsdmpc.check.safety import CheckSpec, check
    from nbsdmpc.io.trajectory import Trajectory
    t = np.arange(31) * 0.1
    positions = np.tile([0.0, 0.5, 1.5], (31, 1, 1))  # a drone hovering 0.5 m beside the path
    traj = Trajectory(t=t, positions=positions, velocities=np.zeros_like(positions),
                      extra=np.zeros((31, 1, 3)), extra_columns=("ax", "ay", "az"))
    spec = dict(model="double_integrator", dt=0.1, d_safe=0.4, downwash=1.0, workspace_min=(-5, -5, 0),
                workspace_max=(5, 5, 3))
    assert check(traj, CheckSpec(**spec, obstacles=(PATH_OBSTACLE,))).ok  # 0.5 m > 0.3 m
    wide = dict(PATH_OBSTACLE, radius=0.6)
    report = check(traj, CheckSpec(**spec, obstacles=(wide,)))
    (violation,) = report.violations
    assert violation.kind == "obstacle" and abs(violation.t - 1.0) < 0.06 and abs(violation.value + 0.1) < 1e-6


def test_scripted_path_is_linear_between_rows_and_held_outside(tmp_path):
    text = TINY_UNICYCLE.replace("[planner.decentral]", "[[obstacles]]\nshape = \"cylinder\"\nradius = 2.0\n"
                                 "path = [[1.0, 0.0, 30.0, 0.0], [3.0, 10.0, 30.0, 0.0]]\n[planner.decentral]")
    sc = scenario.load(write(tmp_path, text))
    (ob,) = sc.obstacles
    np.testing.assert_allclose(ob.at([0.0, 2.0, 9.0]), [[0, 30, 0], [5, 30, 0], [10, 30, 0]])
    assert ob.to_dict()["path"][1] == [3.0, 10.0, 30.0, 0.0]
    from nbsdmpc.errors import InputError
    for bad, fragment in [("path = [[1.0, 0.0, 30.0, 0.0], [1.0, 1.0, 30.0, 0.0]]", "path: expected the rows' times"),
                          ("path = [[1.0, 0.0, 30.0]]", r"path\[0\].row: expected a list of 4 numbers"),
                          ("center = [0.0, 30.0, 0.0]\npath = [[1.0, 0.0, 30.0, 0.0]]", "center: expected either")]:
        with pytest.raises(InputError, match=fragment):
            scenario.load(write(tmp_path, TINY_UNICYCLE.replace(
                "[planner.decentral]", f"[[obstacles]]\nradius = 2.0\n{bad}\n[planner.decentral]")))


def test_seed000_scenarios_have_poles_and_a_moving_obstacle():
    for name, n in (("seed000_square_obstacles", 4), ("seed000_triangle_dynamic", 3)):
        sc = scenario.load(name)
        assert sc.n_agents == n and sc.model_name == "double_integrator" and sc.q_formation > 0
        shapes = [o.shape for o in sc.obstacles]
        assert shapes.count("cylinder") >= 2 and any(o.path is not None for o in sc.obstacles)
