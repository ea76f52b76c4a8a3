"""metrics.py against values computed by hand on made-up trajectories (no planner, no solver)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from nbsdmpc import metrics, scenario
from nbsdmpc.closed_loop import Result
from nbsdmpc.planning import StepInfo

from .conftest import TINY_UNICYCLE, write

SAFE = SimpleNamespace(collision_rate_pct=0.0, min_separation_m=7.0, ok=True, n_collision_pairs=0,
                       min_obstacle_clearance_m=math.inf, violations=())


def made_up(tmp_path, positions, velocities=None, references=None, final_arrival=0.0, active=None, inputs=None,
            infos=(), invalid_inputs=0):
    """A Result of the tiny unicycle scenario (2 drones, its dt and energy model) with the given arrays."""
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    positions = np.asarray(positions, float)
    K1, N = positions.shape[:2]
    return Result(scenario=sc, planner="made-up", reference=SimpleNamespace(final_arrival=final_arrival),
                  t=np.arange(K1) * sc.dt, states=np.zeros((K1, N, 4)),
                  inputs=np.zeros((K1 - 1, N, 2)) if inputs is None else np.asarray(inputs, float),
                  positions=positions, velocities=np.zeros((K1, N, 3)) if velocities is None else np.asarray(velocities),
                  references=positions.copy() if references is None else np.asarray(references, float),
                  infos=tuple(infos), complete=True, invalid_inputs=invalid_inputs, active=active)


def test_thrust_carries_gravity_and_drag_with_their_signs(tmp_path):
    """Drone 0 climbs at a constant 5 m/s: T = m g + drag 25 (drag opposes the climb); drone 1 accelerates
    upwards at 1 m/s² from rest: T = m (g + 1) over the one interval."""
    v = np.zeros((2, 2, 3))
    v[:, 0, 2] = 5.0
    result = made_up(tmp_path, np.zeros((2, 2, 3)), velocities=v)
    sc = result.scenario
    v[1, 1, 2] = sc.dt  # a = 1 m/s² over dt
    e, g = sc.energy, metrics.GRAVITY
    climb = e.hover_power * ((e.mass * g + e.drag * 25.0) / (e.mass * g)) ** 1.5 + e.drag * 125.0
    push = e.hover_power * ((e.mass * (g + 1.0)) / (e.mass * g)) ** 1.5
    np.testing.assert_allclose(metrics.energy_per_drone_j(result), [climb * sc.dt, push * sc.dt], rtol=1e-12)


def test_energy_uses_every_interval_and_the_velocity_at_its_start(tmp_path):
    """Three samples, speeds 0, 3, 0 along x (drag only): the first interval at v = 0 costs hover plus the
    acceleration's share, the second at v = 3 adds drag |v|^3; fewer than two samples cost nothing."""
    v = np.zeros((3, 2, 3))
    v[1, :, 0] = 3.0
    result = made_up(tmp_path, np.zeros((3, 2, 3)), velocities=v)
    sc = result.scenario
    e, g, dt = sc.energy, metrics.GRAVITY, sc.dt
    first = e.hover_power * (math.hypot(e.mass * 3.0 / dt, e.mass * g) / (e.mass * g)) ** 1.5
    thrust = np.array([-e.mass * 3.0 / dt + e.drag * 9.0, 0.0, e.mass * g])
    second = e.hover_power * (np.linalg.norm(thrust) / (e.mass * g)) ** 1.5 + e.drag * 27.0
    np.testing.assert_allclose(metrics.energy_per_drone_j(result), (first + second) * dt, rtol=1e-12)
    one = made_up(tmp_path, np.zeros((1, 2, 3)))
    assert metrics.energy_per_drone_j(one).tolist() == [0.0, 0.0]


def test_path_lengths_sum_each_drones_chords(tmp_path):
    p = np.zeros((3, 2, 3))
    p[1, 0], p[2, 0] = [3.0, 4.0, 0.0], [3.0, 4.0, 12.0]  # 5 + 12
    p[2, 1] = [0.0, 1.0, 0.0]
    np.testing.assert_allclose(metrics.path_lengths(made_up(tmp_path, p)), [17.0, 1.0])


def test_mission_time_is_the_first_time_from_which_all_stay_arrived(tmp_path):
    """Errors of drone 0 over 6 samples: 2 tol, 1.5 tol, tol exactly, 0, 0, 0 (the tolerance counts as arrived);
    drone 1 always 0; no sample before the last keyframe's arrival counts."""
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    tol, dt = sc.goal_tolerance, sc.dt
    p = np.zeros((6, 2, 3))
    ref = p.copy()
    ref[:, 0, 0] = [2 * tol, 1.5 * tol, tol, 0.0, 0.0, 0.0]
    assert metrics.mission_time(made_up(tmp_path, p, references=ref)) == pytest.approx(2 * dt)
    assert metrics.mission_time(made_up(tmp_path, p, references=ref, final_arrival=4 * dt)) == pytest.approx(4 * dt)
    ref[3, 0, 0] = 2 * tol  # leaves again: arrived for good only from sample 4
    assert metrics.mission_time(made_up(tmp_path, p, references=ref)) == pytest.approx(4 * dt)
    ref[-1, 1, 0] = 2 * tol  # the last sample fails: never
    assert metrics.mission_time(made_up(tmp_path, p, references=ref)) is None
    still = np.zeros((6, 2, 3))
    assert metrics.mission_time(made_up(tmp_path, still)) == 0.0


def test_dropped_drones_count_neither_in_mission_time_nor_as_deadlocked(tmp_path):
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    tol = sc.goal_tolerance
    p = np.zeros((4, 2, 3))
    ref = p.copy()
    ref[:, 1, 0] = 5.0  # drone 1 never arrives
    ref[-1, 0, 0] = tol  # drone 0 ends exactly at the tolerance: arrived
    assert metrics.deadlocked_drones(made_up(tmp_path, p, references=ref)) == 1
    assert metrics.mission_time(made_up(tmp_path, p, references=ref)) is None
    active = np.ones((4, 2), bool)
    active[2:, 1] = False  # drone 1 drops out at sample 2
    dropped = made_up(tmp_path, p, references=ref, active=active)
    assert metrics.deadlocked_drones(dropped) == 0
    assert metrics.mission_time(dropped) == pytest.approx(2 * sc.dt)  # its earlier samples still count


def test_compute_reports_times_effort_and_failures_as_defined(tmp_path):
    """Step times and per-drone solve times as given; control effort Σ_k Σ_j r_j u_j² dt per drone, mean
    over drones; solver failures include the replaced non-finite outputs."""
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    infos = [StepInfo(0.5, np.array([0.1, 0.2]), 1, np.zeros((2, 2, 3)), failed_solves=2, detours=1),
             StepInfo(1.5, np.array([0.3, 0.4]), 0, np.zeros((2, 2, 3)))]
    u = np.zeros((2, 2, 2))
    u[0, 0] = [2.0, 1.0]  # drone 0: r = (0.1, 1) -> 0.1 * 4 + 1 * 1 = 1.4 per dt
    u[1, 1] = [0.0, 3.0]  # drone 1: 9
    values = metrics.compute(made_up(tmp_path, np.zeros((3, 2, 3)), inputs=u, infos=infos, invalid_inputs=2), SAFE)
    r = np.array(sc.r)
    assert r.tolist() == [0.1, 1.0]
    assert values["compute_time_per_step_s"] == pytest.approx(1.0)
    assert values["compute_time_total_s"] == pytest.approx(2.0)
    assert values["compute_time_per_agent_ms"] == pytest.approx(250.0)
    assert values["compute_time_per_step_p95_s"] == pytest.approx(np.percentile([0.5, 1.5], 95))
    assert values["compute_time_per_agent_p95_ms"] == pytest.approx(np.percentile([100, 200, 300, 400], 95))
    assert values["control_effort_mean"] == pytest.approx((1.4 + 9.0) * sc.dt / 2)
    assert values["solver_failures"] == 3 and values["failed_local_solves"] == 2
    assert values["detour_drone_steps"] == 1 and values["steps"] == 2 and values["n_agents"] == 2
    empty = metrics.compute(made_up(tmp_path, np.zeros((1, 2, 3))), SAFE)
    assert empty["compute_time_per_step_s"] == 0.0 and empty["accel_sq_per_drone"] == 0.0
    assert empty["control_effort_mean"] == 0.0 and empty["compute_time_per_step_p95_s"] == 0.0
