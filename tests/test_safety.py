"""The continuous-time safety checker and the trajectory.csv contract it reads."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nbsdmpc.check.safety import CheckSpec, Violation, check, check_run, interval_positions
from nbsdmpc.errors import InputError
from nbsdmpc.io.trajectory import Trajectory, read_csv, write_csv

BIG = 1e4
DI_COLUMNS = ("ax", "ay", "az")
UNI_COLUMNS = ("heading", "speed", "turn_rate")


# ---------- builders (independent of the checker's formulas) ----------


def di_traj(p0, v0, accels, dt: float) -> Trajectory:
    """Double-integrator samples from p0, v0 (N, 3) and per-step accelerations (K, N, 3), exact ZOH."""
    p, v = [np.asarray(p0, float)], [np.asarray(v0, float)]
    accels = np.asarray(accels, float)
    for a in accels:
        p.append(p[-1] + v[-1] * dt + 0.5 * a * dt**2)
        v.append(v[-1] + a * dt)
    extra = np.concatenate([accels, accels[-1:]])
    return Trajectory(np.arange(len(p)) * dt, np.array(p), np.array(v), extra, DI_COLUMNS)


def uni_traj(xy0, z, heading0, inputs, dt: float) -> Trajectory:
    """Unicycle samples by the closed-form circle (not the sinc form the checker uses); inputs (K, N, 2)."""
    xy, chi = [np.asarray(xy0, float)], [np.asarray(heading0, float)]
    inputs = np.asarray(inputs, float)
    for u in inputs:
        speed, turn = u[:, 0], u[:, 1]
        c0, s0 = np.cos(chi[-1]), np.sin(chi[-1])
        c1, s1 = np.cos(chi[-1] + turn * dt), np.sin(chi[-1] + turn * dt)
        straight = np.abs(turn) < 1e-12
        r = np.divide(speed, turn, out=np.zeros_like(speed), where=~straight)
        dx = np.where(straight, speed * dt * c0, r * (s1 - s0))
        dy = np.where(straight, speed * dt * s0, -r * (c1 - c0))
        xy.append(xy[-1] + np.column_stack([dx, dy]))
        chi.append(chi[-1] + turn * dt)
    xy, chi = np.array(xy), np.array(chi)
    u_all = np.concatenate([inputs, inputs[-1:]])
    k1, n = chi.shape
    positions = np.concatenate([xy, np.broadcast_to(np.asarray(z, float), (k1, n))[..., None]], axis=-1)
    speed = u_all[..., 0]
    velocities = np.stack([speed * np.cos(chi), speed * np.sin(chi), np.zeros_like(chi)], axis=-1)
    extra = np.stack([chi, speed, u_all[..., 1]], axis=-1)
    return Trajectory(np.arange(k1) * dt, positions, velocities, extra, UNI_COLUMNS)


def spec(model: str, dt: float = 1.0, **kw) -> CheckSpec:
    """A CheckSpec with a huge workspace and no obstacles or limits unless given."""
    base = dict(model=model, dt=dt, d_safe=1.0, downwash=1.0, workspace_min=(-BIG,) * 3, workspace_max=(BIG,) * 3)
    return CheckSpec(**(base | kw))


def sample_min_distance(traj: Trajectory) -> float:
    """The naive check: smallest pair distance at the samples only."""
    diff = traj.positions[:, :, None, :] - traj.positions[:, None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    n = traj.n_agents
    d[:, np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


# ---------- collisions between samples ----------


def test_double_integrators_crossing_between_samples_collide():
    traj = di_traj([[-5, 0, 10], [5, 0, 10]], [[10, 0, 0], [-10, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    assert sample_min_distance(traj) == pytest.approx(10.0)  # the samples alone look safe
    sp = spec("double_integrator")
    report = check(traj, sp)
    assert not report.ok
    assert report.min_separation_m == pytest.approx(0.0, abs=1e-9)
    assert report.min_separation_pair == (0, 1)
    assert abs(report.min_separation_t - 0.5) <= sp.dt / sp.substeps
    assert report.agents_in_collision == (0, 1) and report.n_collision_pairs == 1
    assert report.collision_rate_pct == pytest.approx(100.0)
    worst = report.worst()
    assert worst.kind == "collision" and worst.agents == (0, 1)
    assert abs(worst.t - 0.5) <= sp.dt / sp.substeps
    assert "drones 0 and 1" in worst.describe() and "t = 0.50 s" in worst.describe()


def test_unicycle_arc_collides_where_the_chord_is_clear():
    radius, dt = 5.0, 1.0
    turn = np.pi / dt  # half a circle per step, from (R, 0) to (-R, 0) through (0, R)
    traj = uni_traj([[radius, 0], [0, radius]], [10, 10], [np.pi / 2, 0.0],
                    [[[radius * turn, turn], [0.0, 0.0]]], dt)
    assert sample_min_distance(traj) == pytest.approx(radius * np.sqrt(2))
    chord_min = np.abs(traj.positions[0, 1, 1] - 0.0)  # the chord is y = 0; the other drone is at y = R
    assert chord_min == pytest.approx(radius)  # a straight-line check says safe
    sp = spec("unicycle", dt)
    report = check(traj, sp)
    assert not report.ok
    assert report.min_separation_m < 0.05
    assert abs(report.min_separation_t - 0.5) <= dt / sp.substeps
    assert report.worst().kind == "collision" and report.worst().agents == (0, 1)


def test_unicycle_arc_clears_a_drone_the_chord_would_hit():
    radius, dt = 5.0, 1.0
    turn = np.pi / dt
    traj = uni_traj([[radius, 0], [0, 0]], [10, 10], [np.pi / 2, 0.0], [[[radius * turn, turn], [0.0, 0.0]]], dt)
    report = check(traj, spec("unicycle", dt))
    assert report.ok, [v.describe() for v in report.violations]
    assert radius * np.cos(np.pi / 38) - 1e-9 <= report.min_separation_m <= radius + 1e-9


def test_downwash_makes_vertical_neighbours_collide():
    traj = di_traj([[0, 0, 10], [0, 0, 11.5]], np.zeros((2, 3)), np.zeros((2, 2, 3)), dt=1.0)
    squashed = check(traj, spec("double_integrator", downwash=2.0))
    assert squashed.min_separation_m == pytest.approx(0.75)
    assert not squashed.ok and squashed.worst().kind == "collision"
    assert squashed.worst().value == pytest.approx(0.75)
    round_ = check(traj, spec("double_integrator", downwash=1.0))
    assert round_.ok and round_.min_separation_m == pytest.approx(1.5)


def test_clean_pass_reports_the_closest_approach():
    traj = di_traj([[-5, 0, 10], [5, 2, 10], [0, 50, 10]], [[10, 0, 0], [-10, 0, 0], [0, 0, 0]],
                   np.zeros((2, 3, 3)), dt=1.0)
    report = check(traj, spec("double_integrator", d_safe=1.5))
    assert report.ok and report.worst() is None
    assert report.min_separation_m == pytest.approx(2.0, abs=1e-9)
    assert report.min_separation_pair == (0, 1)
    assert report.min_separation_t == pytest.approx(0.5, abs=1e-9)
    assert report.agents_in_collision == () and report.collision_rate_pct == 0.0
    assert report.min_obstacle_clearance_m == np.inf
    assert json.loads(json.dumps(report.to_dict()))["min_separation_pair"] == [0, 1]


def test_a_pair_within_the_tolerance_of_d_safe_is_no_collision():
    """The checker forgives solver round-off of `tolerance` below d_safe, and no more."""
    for gap, collides in ((1.0 - 0.5e-6, False), (1.0 - 2e-6, True)):
        traj = di_traj([[0, 0, 5], [gap, 0, 5]], np.zeros((2, 3)), np.zeros((2, 2, 3)), dt=1.0)
        report = check(traj, spec("double_integrator"))
        assert report.ok is not collides and report.n_collision_pairs == int(collides)
        assert report.min_separation_m == pytest.approx(gap, abs=1e-12)


def test_single_agent_has_infinite_separation():
    traj = di_traj([[0, 0, 0]], [[1, 0, 0]], np.zeros((3, 1, 3)), dt=0.5)
    report = check(traj, spec("double_integrator", dt=0.5))
    assert report.ok and report.min_separation_m == np.inf and report.min_separation_pair is None
    assert report.to_dict()["min_separation_m"] is None


def test_pruned_search_matches_brute_force_over_all_pairs():
    rng = np.random.default_rng(7)
    n, k, dt = 30, 8, 0.5
    traj = di_traj(rng.uniform(0, 12, (n, 3)), rng.normal(0, 2, (n, 3)), rng.normal(0, 2, (k, n, 3)), dt)
    sp = spec("double_integrator", dt=dt, d_safe=2.0, downwash=1.7)
    report = check(traj, sp)
    scale = np.array([1, 1, 1 / sp.downwash])
    s = np.linspace(0, dt, sp.substeps)
    i, j = np.triu_indices(n, 1)
    best = np.full(len(i), np.inf)
    for step in range(k):
        q = interval_positions(traj, sp.model, dt, step, s) * scale
        a, b = q[:-1, i] - q[:-1, j], q[1:, i] - q[1:, j]
        d = b - a
        u = np.clip(-np.sum(a * d, -1) / np.maximum(np.sum(d * d, -1), 1e-300), 0, 1)
        best = np.minimum(best, np.linalg.norm(a + u[..., None] * d, axis=-1).min(axis=0))
    assert report.min_separation_m == pytest.approx(best.min(), abs=1e-9)
    colliding = {(int(x), int(y)) for x, y, dist in zip(i, j, best) if dist < sp.d_safe - sp.tolerance}
    assert colliding  # the random case is dense enough to collide
    assert {v.agents for v in report.violations if v.kind == "collision"} == colliding
    assert report.n_collision_pairs == len(colliding)
    assert report.agents_in_collision == tuple(sorted({a for p in colliding for a in p}))


# ---------- interpolation is the exact motion ----------


def test_double_integrator_interpolation_is_exact():
    rng = np.random.default_rng(1)
    dt = 0.7
    p0, v0, a = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=(1, 3, 3))
    traj = di_traj(p0, v0, a, dt)
    s = np.sort(rng.uniform(0, dt, 9))
    got = interval_positions(traj, "double_integrator", dt, 0, s)
    for agent in range(3):
        sol = solve_ivp(lambda t, y: np.concatenate([y[3:], a[0, agent]]), (0, dt),
                        np.concatenate([p0[agent], v0[agent]]), t_eval=s, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(got[:, agent], sol.y[:3].T, atol=1e-8)


def test_unicycle_interpolation_matches_rk4():
    rng = np.random.default_rng(2)
    dt, n = 1.3, 4
    heading, speed = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 8, n)
    turn = np.array([0.0, 0.4, -1.1, 2.5])
    traj = uni_traj(rng.normal(size=(n, 2)), rng.uniform(5, 9, n), heading,
                    np.column_stack([speed, turn])[None], dt)
    s = np.sort(rng.uniform(0, dt, 7))
    got = interval_positions(traj, "unicycle", dt, 0, s)

    def rk4_to(t_end: float) -> np.ndarray:
        state = np.column_stack([traj.positions[0, :, :2], heading])
        f = lambda x: np.column_stack([speed * np.cos(x[:, 2]), speed * np.sin(x[:, 2]), turn])  # noqa: E731
        steps = 2000
        h = t_end / steps
        for _ in range(steps):
            k1 = f(state)
            k2 = f(state + h / 2 * k1)
            k3 = f(state + h / 2 * k2)
            k4 = f(state + h * k3)
            state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return state

    for m, t in enumerate(s):
        np.testing.assert_allclose(got[m, :, :2], rk4_to(t)[:, :2], atol=1e-9)
        np.testing.assert_allclose(got[m, :, 2], traj.positions[0, :, 2])  # altitude held
    np.testing.assert_allclose(interval_positions(traj, "unicycle", dt, 0, np.array([dt]))[0],
                               traj.positions[1], atol=1e-9)


@pytest.mark.parametrize("dt", [1.0, 2.5])
def test_generic_model_uses_hermite_through_samples(dt):
    traj = di_traj([[0, 0, 0]], [[1, 0, 0]], [[[2, 0, 0]]], dt=dt)
    generic = Trajectory(traj.t, traj.positions, traj.velocities, np.zeros((2, 1, 0)), ())
    s = np.array([0.0, 0.3, 0.7, 1.0]) * dt
    got = interval_positions(generic, "point_mass", dt, 0, s)
    np.testing.assert_allclose(got[:, 0, 0], s + s**2, atol=1e-12)  # a cubic Hermite reproduces a quadratic


def test_unicycle_in_wind_adds_the_drift_to_the_arc():
    """The logged ground velocity is airspeed plus a constant wind w: the motion is the arc plus w s."""
    dt, w = 1.5, np.array([1.2, -0.7])
    calm = uni_traj([[0.0, 0.0], [10.0, 3.0]], 50.0, [0.3, -2.0], [[[6.0, 0.5], [4.0, -0.8]]], dt)
    positions, velocities = calm.positions.copy(), calm.velocities.copy()
    positions[1, :, :2] += w * dt
    velocities[..., :2] += w
    windy = Trajectory(calm.t, positions, velocities, calm.extra, calm.extra_columns)
    s = np.array([0.2, 0.8, dt])
    expected = interval_positions(calm, "unicycle", dt, 0, s)
    expected[..., :2] += w * s[:, None, None]
    np.testing.assert_allclose(interval_positions(windy, "unicycle", dt, 0, s), expected, atol=1e-12)


# ---------- obstacles, workspace, limits ----------


def test_moving_sphere_hit_between_samples_is_named():
    traj = di_traj([[0, 0, 5], [0, 30, 5]], np.zeros((2, 3)), np.zeros((3, 2, 3)), dt=1.0)
    sphere = {"shape": "sphere", "center": [15, 0, 5], "radius": 1.0, "velocity": [-10, 0, 0]}
    report = check(traj, spec("double_integrator", obstacles=(sphere,)))
    assert report.min_obstacle_clearance_m == pytest.approx(-1.0, abs=1e-9)
    hits = [v for v in report.violations if v.kind == "obstacle"]
    assert [v.agents for v in hits] == [(0,)]
    assert hits[0].t == pytest.approx(1.5, abs=0.05)
    assert "obstacle 0 (sphere)" in hits[0].describe() and "drone 0" in hits[0].describe()


def test_vertical_cylinder_is_infinite_in_z():
    traj = di_traj([[0, 0, 50], [0, 10, 50]], [[6, 0, 0], [0, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    cylinder = {"shape": "cylinder", "center": [3, 0, 0], "radius": 1.0, "velocity": [0, 0, 0]}
    report = check(traj, spec("double_integrator", obstacles=(cylinder,)))
    assert [v.agents for v in report.violations if v.kind == "obstacle"] == [(0,)]
    assert report.min_obstacle_clearance_m == pytest.approx(-1.0, abs=1e-9)
    sphere = dict(cylinder, shape="sphere")
    assert check(traj, spec("double_integrator", obstacles=(sphere,))).ok


def test_workspace_excursion_is_named():
    traj = di_traj([[0, 0, 8], [5, 0, 5]], [[0, 0, 4], [0, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    report = check(traj, spec("double_integrator", workspace_min=(-10, -10, 0), workspace_max=(10, 10, 10)))
    (v,) = report.violations
    assert (v.kind, v.agents, v.detail, v.limit) == ("workspace", (0,), "z", 10.0)
    assert v.value == pytest.approx(12.0) and v.t == pytest.approx(1.0)
    assert "above the maximum" in v.describe()


def test_a_jump_the_model_cannot_fly_is_flagged():
    traj = di_traj([[0, 0, 0], [20, 0, 0]], np.zeros((2, 3)), np.zeros((3, 2, 3)), dt=1.0)
    assert check(traj, spec("double_integrator")).ok  # at rest: every interval ends on the next sample
    jumped = traj.positions.copy()
    jumped[2:, 1, 1] += 0.05  # drone 1 moves 5 cm sideways between t = 1 and 2 with zero velocity
    traj = Trajectory(traj.t, jumped, traj.velocities, traj.extra, traj.extra_columns)
    (v,) = check(traj, spec("double_integrator")).violations
    assert (v.kind, v.agents, v.t) == ("continuity", (1,), 2.0) and v.value == pytest.approx(0.05)
    assert "model's motion" in v.describe()


def test_speed_and_acceleration_limits():
    traj = di_traj([[0, 0, 0], [20, 0, 0]], [[3, 0, 0], [0, 0, 0]], [[[0, 0, 0], [0, -1.5, 0]]], dt=1.0)
    report = check(traj, spec("double_integrator", v_max=2.0, a_max=1.0))
    kinds = {(v.kind, v.agents, v.detail) for v in report.violations}
    assert kinds == {("speed", (0,), "|vx|"), ("acceleration", (1,), "|ay|")}
    assert check(traj, spec("double_integrator", v_max=3.5, a_max=2.0)).ok


def test_unicycle_speed_limit_and_collision_first():
    traj = uni_traj([[0, 0], [100, 0], [0, 0.5]], [5, 5, 5], [0, 0, 0],
                    [[[12, 0], [5, 0], [12, 0]]], dt=1.0)
    report = check(traj, spec("unicycle", v_max=10.0))
    speed = sorted(v.agents for v in report.violations if v.kind == "speed")
    assert speed == [(0,), (2,)]
    assert report.worst().kind == "collision" and report.worst().agents == (0, 2)
    assert isinstance(report.worst(), Violation) and report.violations[0] == report.worst()


# ---------- trajectory.csv ----------


def test_csv_round_trip(tmp_path: Path):
    rng = np.random.default_rng(3)
    traj = di_traj(rng.normal(0, 100, (5, 3)), rng.normal(size=(5, 3)), rng.normal(size=(6, 5, 3)), dt=0.1)
    path = tmp_path / "trajectory.csv"
    write_csv(path, traj)
    back = read_csv(path)
    assert back.extra_columns == DI_COLUMNS and back.n_agents == 5 and back.n_steps == 6
    for name in ("t", "positions", "velocities", "extra"):
        np.testing.assert_allclose(getattr(back, name), getattr(traj, name), rtol=1e-9, atol=1e-12)
    assert path.read_text().splitlines()[0] == "t,agent,x,y,z,vx,vy,vz,ax,ay,az"
    assert [p.name for p in tmp_path.iterdir()] == ["trajectory.csv"]  # no temp file left behind


def _write_lines(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "trajectory.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _good_lines() -> list[str]:
    rows = ["t,agent,x,y,z,vx,vy,vz,ax,ay,az"]
    for k in range(3):
        for a in range(2):
            rows.append(f"{k * 0.5},{a},{a},{k},1,0,0,0,0,0,0")
    return rows


@pytest.mark.parametrize("edit, needle", [
    (lambda rows: [",".join(r.split(",")[:5] + r.split(",")[6:]) for r in rows], 'column "vx" missing'),
    (lambda rows: rows[:3] + [rows[3].replace(",1,0,0", ",abc,0,0", 1)] + rows[4:], '"abc" is not a number'),
    (lambda rows: rows[:4] + rows[5:], 'column "agent"'),
    (lambda rows: rows[:2] + [rows[2].replace(",1,0,0", ",nan,0,0", 1)] + rows[3:], "not finite"),
    (lambda rows: rows[:1], "no data rows"),
    (lambda rows: rows[:3] + ["0.7,0,0,1,1,0,0,0,0,0,0", "0.7,1,1,1,1,0,0,0,0,0,0"] + rows[5:], 'column "t"'),
])
def test_malformed_csv_raises_input_error_naming_the_file(tmp_path: Path, edit, needle):
    assert read_csv(_write_lines(tmp_path, _good_lines())).n_agents == 2
    path = _write_lines(tmp_path, edit(_good_lines()))
    with pytest.raises(InputError) as info:
        read_csv(path)
    message = str(info.value)
    assert str(path) in message and needle in message and "\n" not in message


# ---------- check_run and run.json ----------


def _run_dir(tmp_path: Path, traj: Trajectory, **overrides) -> Path:
    run = {"model": "double_integrator", "dt": 1.0, "d_safe": 1.0, "downwash": 1.0, "n_agents": traj.n_agents,
           "workspace": {"min": [-100, -100, -100], "max": [100, 100, 100]}, "obstacles": [],
           "limits": {"v_max": 20.0, "a_max": 5.0}} | overrides
    (tmp_path / "run.json").write_text(json.dumps(run))
    write_csv(tmp_path / "trajectory.csv", traj)
    return tmp_path


def test_check_run_reads_the_run_directory(tmp_path: Path):
    traj = di_traj([[-5, 0, 10], [5, 0, 10]], [[10, 0, 0], [-10, 0, 0]], np.zeros((1, 2, 3)), dt=1.0)
    report = check_run(_run_dir(tmp_path, traj))
    assert report.agents_in_collision == (0, 1)
    assert report.min_separation_m == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("overrides, needle", [
    ({"d_safe": "big"}, 'key "d_safe"'),
    ({"n_agents": 3}, '"n_agents"'),
    ({"workspace": {"min": [0, 0]}}, 'key "workspace.min"'),
    ({"obstacles": [{"shape": "cube", "center": [0, 0, 0], "radius": 1}]}, 'key "obstacles[0].shape"'),
    ({"limits": {"v_max": -1}}, 'key "limits.v_max"'),
    ({"dt": 0.5}, 'column "t"'),
])
def test_bad_run_json_raises_input_error(tmp_path: Path, overrides, needle):
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((2, 2, 3)), dt=1.0)
    with pytest.raises(InputError) as info:
        check_run(_run_dir(tmp_path, traj, **overrides))
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_missing_run_json_key(tmp_path: Path):
    traj = di_traj([[0, 0, 0], [5, 0, 0]], np.zeros((2, 3)), np.zeros((1, 2, 3)), dt=1.0)
    run_dir = _run_dir(tmp_path, traj)
    run = json.loads((run_dir / "run.json").read_text())
    del run["downwash"]
    (run_dir / "run.json").write_text(json.dumps(run))
    with pytest.raises(InputError, match=r'run\.json: key "downwash" missing'):
        check_run(run_dir)


# ---------- scale ----------


def test_performance_smoke_300_drones_100_steps():
    rng = np.random.default_rng(4)
    n, k, dt, spacing = 300, 100, 0.2, 4.0
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    p0 = grid * np.array([spacing, spacing, 2 * spacing])  # scaled by 1/c = 1/2 the layers are 4 m apart too
    # common drift plus a bounded per-drone wobble: every drone stays within 0.5 m of its drifting slot
    t = np.arange(k + 1) * dt
    phase, omega = rng.uniform(0, 2 * np.pi, (n, 3)), rng.uniform(0.5, 1.5, (n, 3))
    drift = np.array([1.0, -0.5, 0.2])
    amp = 0.25
    positions = p0 + drift * t[:, None, None] + amp * np.sin(omega * t[:, None, None] + phase)
    velocities = drift + amp * omega * np.cos(omega * t[:, None, None] + phase)
    traj = Trajectory(t, positions, velocities, np.zeros((k + 1, n, 0)), ())
    start = time.perf_counter()
    report = check(traj, spec("hermite_generic", dt=dt, d_safe=2.0, downwash=2.0, v_max=5.0))
    elapsed = time.perf_counter() - start
    assert report.ok, report.worst().describe()
    # wobble <= 0.25 m per axis per drone; neighbouring slots are 4 m apart (ellipsoidal) in every direction
    assert spacing - 2 * amp * np.sqrt(3) <= report.min_separation_m <= sample_min_scaled(traj, 2.0) + 1e-9
    assert elapsed < 30.0  # loose: the target is a few seconds


def sample_min_scaled(traj: Trajectory, downwash: float) -> float:
    """Smallest ellipsoidal pair distance at the samples (an upper bound on the continuous minimum)."""
    from scipy.spatial import cKDTree

    scale = np.array([1, 1, 1 / downwash])
    return min(float(cKDTree(p * scale).query(p * scale, k=2)[0][:, 1].min()) for p in traj.positions)
