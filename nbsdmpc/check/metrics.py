"""Metrics of a run (DESIGN section 4.2). Safety figures come from the continuous-time checker.

Energy model (multirotor, momentum theory plus parasitic drag), per drone and sample k:
    thrust  T_k = m (a_k + g e_z) + drag |v_k| v_k            (N; a_k from the sampled velocities)
    power   P_k = P_hover (|T_k| / (m g))^(3/2) + drag |v_k|^3   (W)
    energy  = sum_k P_k dt over the run, summed over the fleet, in kJ.
m = energy.mass, P_hover = energy.hover_power, drag = energy.drag from the scenario. The unicycle flies
level, so its a_k is horizontal (the change of its velocity vector: the centripetal part V omega included).
Manoeuvre measures, which hover does not swamp: the excess energy sum_k (P_k - P_hover) dt (the energy above
hovering for the same time, fleet total, kJ), the integrated squared acceleration sum_k |a_k|^2 dt per drone
(m^2/s^3, fleet mean) and the mean |a_k| over drones and intervals (m/s^2). Tracking error is the mean over drones and samples of the distance to the
reference slot. A drone has arrived when it is within goal_tolerance of its reference; the mission time is
the first time after the last keyframe's arrival from which every drone stays arrived to the end.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from nbsdmpc.check.safety import SafetyReport
if TYPE_CHECKING:  # types only: Result.metrics calls this module
    from nbsdmpc.sim.closed_loop import Result

GRAVITY = 9.81


def accelerations(result: Result) -> np.ndarray:
    """(K, N, 3) each drone's acceleration over every interval, from the sampled velocities."""
    return np.diff(result.velocities, axis=0) / result.scenario.dt


def energy_per_drone_j(result: Result) -> np.ndarray:
    """(N,) energy each drone used over the run (J), by the power model above."""
    e = result.scenario.energy
    v = result.velocities
    if len(v) < 2:
        return np.zeros(v.shape[1])
    dt = result.scenario.dt
    a = accelerations(result)
    vk = v[:-1]
    speed = np.linalg.norm(vk, axis=2, keepdims=True)
    thrust = e.mass * (a + np.array([0.0, 0.0, GRAVITY])) + e.drag * speed * vk
    power = e.hover_power * (np.linalg.norm(thrust, axis=2) / (e.mass * GRAVITY)) ** 1.5 + e.drag * speed[..., 0] ** 3
    return power.sum(axis=0) * dt


def tracking_errors(result: Result) -> np.ndarray:
    """(K+1, N) distance of every drone to its reference at every sample."""
    return np.linalg.norm(result.positions - result.references, axis=2)


def in_show(result: Result) -> np.ndarray:
    """(K+1, N) bool: the drones that have not dropped out (faults.py), whose tracking counts."""
    return np.ones(result.positions.shape[:2], bool) if result.active is None else result.active


def mission_time(result: Result) -> float | None:
    """First time >= the last arrival from which all drones stay within goal_tolerance; None if never."""
    arrived = np.where(in_show(result), tracking_errors(result), 0.0).max(axis=1) <= result.scenario.goal_tolerance
    eligible = result.t >= result.reference.final_arrival - 1e-9
    ok = arrived & eligible
    if not ok[-1]:
        return None
    failing = np.flatnonzero(~ok)
    first = failing[-1] + 1 if len(failing) else 0
    return float(result.t[first])


def deadlocked_drones(result: Result) -> int:
    """Drones still flying the show that end the run farther than goal_tolerance from their slot (never
    arrived: stuck or late), counted apart from collisions."""
    final = tracking_errors(result)[-1]
    return int(np.sum((final > result.scenario.goal_tolerance) & in_show(result)[-1]))


def path_lengths(result: Result) -> np.ndarray:
    """(N,) flown path length of each drone: sum of sample-to-sample chords (O(dt^2) short of the arc)."""
    return np.linalg.norm(np.diff(result.positions, axis=0), axis=2).sum(axis=0)


def compute(result: Result, safety: SafetyReport) -> dict:
    """The metrics.json object of a run."""
    s = result.scenario
    infos = result.infos
    step_times = np.array([i.compute_time_s for i in infos])
    agent_ms = np.concatenate([np.zeros(0), *(i.agent_solve_s for i in infos)]) * 1e3
    errors = tracking_errors(result)
    t_mission = mission_time(result)
    energy = energy_per_drone_j(result)
    failures = int(sum(i.solver_failures for i in infos)) + result.invalid_inputs
    r = np.array(s.r)
    effort = (result.inputs**2 * r).sum(axis=2).sum(axis=0) * s.dt
    accel = np.linalg.norm(accelerations(result), axis=2)  # (K, N)
    hover_kj = s.energy.hover_power * s.dt * accel.size / 1e3  # every drone hovering for every interval
    metrics = {
        "energy_kj": float(energy.sum() / 1e3),
        "excess_energy_kj": float(energy.sum() / 1e3 - hover_kj),
        "accel_sq_per_drone": float((accel**2).sum(axis=0).mean() * s.dt),
        "accel_mean": _mean(accel),
        "tracking_error_m": float(errors[in_show(result)].mean()),
        "collision_rate_pct": float(safety.collision_rate_pct),
        "min_separation_m": _finite(safety.min_separation_m),
        "compute_time_per_step_s": _mean(step_times),
        "compute_time_per_agent_ms": _mean(agent_ms),
        "path_length_m": float(path_lengths(result).mean()),
        "mission_time_s": t_mission,
        "success": bool(result.complete and safety.ok and t_mission is not None),
        "solver_failures": failures,
        "failed_local_solves": int(sum(i.failed_solves for i in infos)),
        "detour_drone_steps": int(sum(i.detours for i in infos)),
        "n_agents": s.n_agents,
        "steps": int(len(result.t) - 1),
        "complete": bool(result.complete),
        "collision_pairs": int(safety.n_collision_pairs),
        "min_obstacle_clearance_m": _finite(safety.min_obstacle_clearance_m),
        "safety_violations": len(safety.violations),
        "final_tracking_error_max_m": float(errors[-1][in_show(result)[-1]].max(initial=0.0)),  # 0: all dropped out
        "energy_per_drone_kj_mean": float(energy.mean() / 1e3),
        "control_effort_mean": float(effort.mean()),
        "compute_time_per_step_p95_s": _pct(step_times, 95),
        "compute_time_per_agent_p95_ms": _pct(agent_ms, 95),
        "compute_time_total_s": float(step_times.sum()),  # the whole transition (seeds 002/004's computation time)
        "infeasible_steps": int(sum(i.infeasible for i in infos)),
        "slack_max_m": float(max((i.slack_m for i in infos), default=0.0)),
        "unsafe_plans_rejected": int(sum(i.rejected for i in infos)),
        "deadlocked_drones": deadlocked_drones(result),
    }
    if result.active is not None:
        metrics["dropped_drones"] = int((~result.active[-1]).sum())
    if result.winds is not None:
        speed = np.linalg.norm(result.winds, axis=2)
        metrics.update(wind_speed_mean_m_s=float(speed.mean()), wind_speed_max_m_s=float(speed.max()))
    ages = np.array([i.info_age for i in infos if i.info_age is not None])
    if len(ages):
        metrics.update(info_age_mean_steps=float(ages[:, 0].mean()), info_age_max_steps=int(ages[:, 1].max()),
                       messages_lost_pct=float(ages[:, 2].mean()))
    logs = [i.log for i in infos if i.log is not None]
    if logs:
        from nbsdmpc.io.bargaining_log import summarize
        metrics.update(summarize(np.vstack(logs)), ir_fallbacks=int(sum(i.ir_fallbacks for i in infos)))
    return metrics


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if x.size else 0.0


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else 0.0


def _finite(x: float) -> float | None:
    """JSON has no inf: None stands for 'no pair / no obstacle'."""
    return float(x) if np.isfinite(x) else None
