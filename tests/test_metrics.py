"""metrics.py against values computed by hand on made-up trajectories (no planner, no solver)."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from nbsdmpc.check import metrics
from nbsdmpc.io import bargaining_log
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import Result

from .conftest import TINY_UNICYCLE, write

SAFE = SimpleNamespace(collision_rate_pct=0.0, min_separation_m=7.0, ok=True, n_collision_pairs=0,
                       min_obstacle_clearance_m=math.inf, violations=())


def made_up(tmp_path, positions, velocities=None, references=None, final_arrival=0.0, active=None, inputs=None,
            infos=(), invalid_inputs=0, winds=None, complete=True, goal_tolerance=None):
    """A Result of the tiny unicycle scenario (2 drones, its dt and energy model) with the given arrays."""
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    if goal_tolerance is not None:
        sc = dataclasses.replace(sc, goal_tolerance=goal_tolerance)
    positions = np.asarray(positions, float)
    K1, N = positions.shape[:2]
    return Result(scenario=sc, planner="made-up", reference=SimpleNamespace(final_arrival=final_arrival),
                  t=np.arange(K1) * sc.dt, states=np.zeros((K1, N, 4)),
                  inputs=np.zeros((K1 - 1, N, 2)) if inputs is None else np.asarray(inputs, float),
                  positions=positions, velocities=np.zeros((K1, N, 3)) if velocities is None else np.asarray(velocities),
                  references=positions.copy() if references is None else np.asarray(references, float),
                  infos=tuple(infos), complete=complete, invalid_inputs=invalid_inputs, active=active, winds=winds)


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
    u = np.zeros((3, 2, 2))
    u[0, 0] = [2.0, 1.0]  # drone 0: r = (0.1, 1) -> 0.1 * 4 + 1 * 1 = 1.4 per dt
    u[2, 0] = [0.0, 1.0]  # and 1 more
    u[1, 1] = [0.0, 3.0]  # drone 1: 9
    values = metrics.compute(made_up(tmp_path, np.zeros((4, 2, 3)), inputs=u, infos=infos, invalid_inputs=2), SAFE)
    r = np.array(sc.r)
    assert r.tolist() == [0.1, 1.0]
    assert values["compute_time_per_step_s"] == pytest.approx(1.0)
    assert values["compute_time_total_s"] == pytest.approx(2.0)
    assert values["compute_time_per_agent_ms"] == pytest.approx(250.0)
    assert values["compute_time_per_step_p95_s"] == pytest.approx(np.percentile([0.5, 1.5], 95))
    assert values["compute_time_per_agent_p95_ms"] == pytest.approx(np.percentile([100, 200, 300, 400], 95))
    assert values["control_effort_mean"] == pytest.approx((2.4 + 9.0) * sc.dt / 2)
    assert values["solver_failures"] == 3 and values["failed_local_solves"] == 2
    assert values["detour_drone_steps"] == 1 and values["steps"] == 3 and values["n_agents"] == 2
    empty = metrics.compute(made_up(tmp_path, np.zeros((1, 2, 3))), SAFE)
    assert empty["compute_time_per_step_s"] == 0.0 and empty["accel_sq_per_drone"] == 0.0
    assert empty["control_effort_mean"] == 0.0 and empty["compute_time_per_step_p95_s"] == 0.0


def test_energy_is_the_power_model_integrated_over_time(tmp_path):
    """A hovering drone draws P_hover for every interval, one flying 5 m/s level at constant velocity the
    induced power of its thrust |m g e_z + drag |v| v| plus drag |v|^3; the excess is what lies above hover."""
    v = np.zeros((5, 2, 3))
    v[:, 1] = [3.0, 4.0, 0.0]
    result = made_up(tmp_path, np.zeros((5, 2, 3)), velocities=v)
    sc = result.scenario
    K, dt, e, g = 4, sc.dt, sc.energy, metrics.GRAVITY
    thrust = math.sqrt((e.drag * 5.0 * 3.0) ** 2 + (e.drag * 5.0 * 4.0) ** 2 + (e.mass * g) ** 2)
    flying = e.hover_power * (thrust / (e.mass * g)) ** 1.5 + e.drag * 5.0**3
    np.testing.assert_allclose(metrics.energy_per_drone_j(result), [K * dt * e.hover_power, K * dt * flying], rtol=1e-12)
    values = metrics.compute(result, SAFE)
    assert math.isclose(values["energy_kj"], K * dt * (e.hover_power + flying) / 1e3, rel_tol=1e-12)
    assert math.isclose(values["energy_per_drone_kj_mean"], K * dt * (e.hover_power + flying) / 2e3, rel_tol=1e-12)
    assert math.isclose(values["excess_energy_kj"], K * dt * (flying - e.hover_power) / 1e3, rel_tol=1e-9)
    assert values["accel_sq_per_drone"] == 0.0 and values["accel_mean"] == 0.0  # constant velocities


def test_manoeuvre_metrics_integrate_the_acceleration(tmp_path):
    """Over K = 3 intervals drone 1 speeds up by 1 m/s in x in the first and turns (velocity rotated 90 degrees
    at 1 m/s) in the last: |a| = 1/dt and sqrt(2)/dt there, 0 elsewhere; drone 0 keeps still."""
    v = np.zeros((4, 2, 3))
    v[1:, 1] = [1.0, 0.0, 0.0]
    v[-1, 1] = [0.0, 1.0, 0.0]
    result = made_up(tmp_path, np.zeros((4, 2, 3)), velocities=v)
    dt = result.scenario.dt
    values = metrics.compute(result, SAFE)
    a1, a2 = 1.0 / dt, math.sqrt(2.0) / dt
    assert math.isclose(values["accel_sq_per_drone"], (a1**2 + a2**2) * dt / 2, rel_tol=1e-12)
    assert math.isclose(values["accel_mean"], (a1 + a2) / (2 * 3), rel_tol=1e-12)
    e = result.scenario.energy
    hover_kj = e.hover_power * dt * 3 * 2 / 1e3
    assert math.isclose(values["excess_energy_kj"], values["energy_kj"] - hover_kj, rel_tol=1e-12)
    assert values["excess_energy_kj"] > 0.0


def test_tracking_errors_are_distances_to_the_slots(tmp_path):
    """Drone 0 sits 3-4-0 from its slot, drone 1 on it; drone 1 drops out at the last sample, where it is 10 m
    off: the tracking error is the mean over the samples in the show, the final maximum over those at the end."""
    p = np.full((3, 2, 3), 7.0)
    ref = p.copy()
    ref[:, 0] += [3.0, 4.0, 0.0]
    ref[-1, 1] += [10.0, 0.0, 0.0]
    active = np.ones((3, 2), bool)
    active[-1, 1] = False
    result = made_up(tmp_path, p, references=ref, active=active)
    np.testing.assert_allclose(metrics.tracking_errors(result), [[5.0, 0.0], [5.0, 0.0], [5.0, 10.0]])
    values = metrics.compute(result, SAFE)
    assert values["tracking_error_m"] == pytest.approx(5.0 * 3 / 5)
    assert values["final_tracking_error_max_m"] == 5.0
    assert values["dropped_drones"] == 1 and values["deadlocked_drones"] == 1  # drone 0 is 5 m off at the end


def test_a_dropped_drone_does_not_hold_up_the_mission_time(tmp_path):
    """With goal_tolerance 0.5, drone 1 is 3 m off after it dropped out at sample 1: all arrived from t = 0."""
    p = np.zeros((3, 2, 3))
    ref = p.copy()
    ref[1:, 1, 0] = 3.0
    active = np.ones((3, 2), bool)
    active[1:, 1] = False
    assert metrics.mission_time(made_up(tmp_path, p, references=ref, active=active, goal_tolerance=0.5)) == 0.0


def test_success_needs_a_complete_safe_run_that_arrives(tmp_path):
    still = np.zeros((3, 2, 3))
    off = still.copy()
    off[-1, 0, 0] = 5.0  # drone 0 ends 5 m from its slot: never arrived
    unsafe = SimpleNamespace(**{**vars(SAFE), "ok": False})
    assert metrics.compute(made_up(tmp_path, still), SAFE)["success"] is True
    assert metrics.compute(made_up(tmp_path, still), unsafe)["success"] is False
    assert metrics.compute(made_up(tmp_path, still, references=off), SAFE)["success"] is False
    interrupted = metrics.compute(made_up(tmp_path, still, complete=False), SAFE)
    assert interrupted["success"] is False and interrupted["complete"] is False
    assert metrics.compute(made_up(tmp_path, still), SAFE)["complete"] is True


def test_safety_figures_come_from_the_checker_and_infinity_becomes_null(tmp_path):
    report = SimpleNamespace(collision_rate_pct=12.5, min_separation_m=4.25, ok=False, n_collision_pairs=3,
                             min_obstacle_clearance_m=0.75, violations=("a", "b"))
    values = metrics.compute(made_up(tmp_path, np.zeros((2, 2, 3))), report)
    assert values["collision_rate_pct"] == 12.5 and values["min_separation_m"] == 4.25
    assert values["collision_pairs"] == 3 and values["min_obstacle_clearance_m"] == 0.75
    assert values["safety_violations"] == 2
    nothing = metrics.compute(made_up(tmp_path, np.zeros((2, 2, 3))), SAFE)
    assert nothing["min_obstacle_clearance_m"] is None and nothing["min_separation_m"] == 7.0


def test_optional_metrics_appear_only_with_their_data(tmp_path):
    """Wind speeds, the ages of neighbour plans, the hard constraints' counts and the bargaining summary are
    reported from what the steps recorded; a run without them has none of the optional keys."""
    plain = metrics.compute(made_up(tmp_path, np.zeros((3, 2, 3))), SAFE)
    for key in ("dropped_drones", "wind_speed_mean_m_s", "info_age_mean_steps", "bargaining_iterations_mean",
                "ir_fallbacks"):
        assert key not in plain
    assert plain["slack_max_m"] == 0.0 and plain["infeasible_steps"] == 0 and plain["unsafe_plans_rejected"] == 0

    winds = np.zeros((2, 2, 3))
    winds[0, 0] = [3.0, 4.0, 0.0]  # 5 m/s
    winds[1, 1] = [0.0, 0.0, 1.0]  # 1 m/s
    row = np.zeros(len(bargaining_log.COLUMNS))
    log = np.array([row, row])
    log[1, 1] = 1.0  # iteration 1 of step 0, agent 0
    infos = [StepInfo(0.1, np.zeros(2), 0, np.zeros((2, 2, 3)), info_age=(1.0, 2, 10.0), infeasible=1, slack_m=0.25,
                      rejected=2, log=log, ir_fallbacks=1),
             StepInfo(0.1, np.zeros(2), 0, np.zeros((2, 2, 3)), info_age=(3.0, 5, 30.0), infeasible=2, slack_m=0.5,
                      rejected=1, ir_fallbacks=2)]
    values = metrics.compute(made_up(tmp_path, np.zeros((3, 2, 3)), winds=winds, infos=infos), SAFE)
    assert values["wind_speed_mean_m_s"] == pytest.approx(6.0 / 4) and values["wind_speed_max_m_s"] == 5.0
    assert values["info_age_mean_steps"] == 2.0 and values["info_age_max_steps"] == 5
    assert values["messages_lost_pct"] == 20.0
    assert values["infeasible_steps"] == 3 and values["slack_max_m"] == 0.5 and values["unsafe_plans_rejected"] == 3
    assert values["bargaining_iterations_mean"] == 1.0 and values["ir_fallbacks"] == 3


def test_a_run_whose_drones_all_dropped_out_still_has_metrics(tmp_path):
    active = np.ones((3, 2), bool)
    active[-1] = False
    values = metrics.compute(made_up(tmp_path, np.zeros((3, 2, 3)), active=active), SAFE)
    assert values["dropped_drones"] == 2 and values["final_tracking_error_max_m"] == 0.0
    assert values["deadlocked_drones"] == 0
