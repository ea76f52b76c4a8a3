"""Each model's exact discrete dynamics against a numerical integration of its continuous ODE."""

import casadi as ca
import numpy as np
import pytest

from nbsdmpc.models import make_model


def rk4(ode, x, u, dt, steps=2000):
    h = dt / steps
    for _ in range(steps):
        k1 = ode(x, u)
        k2 = ode(x + h / 2 * k1, u)
        k3 = ode(x + h / 2 * k2, u)
        k4 = ode(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def unicycle_ode(x, u):
    return np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]])


def double_integrator_ode(x, u):
    return np.concatenate([x[3:], u])


@pytest.mark.parametrize("omega", [0.0, 1e-7, 1e-3, 0.3, -1.0])
def test_unicycle_step_matches_integration(omega):
    model = make_model("unicycle", 0.1, {})
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.uniform([-10, -10, -np.pi], [10, 10, np.pi])
        u = np.array([rng.uniform(0, 10), omega])
        exact = rk4(unicycle_ode, x, u, model.dt)
        np.testing.assert_allclose(model.step(x, u)[0], exact, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(model.f(x, u)).ravel(), exact, rtol=0, atol=1e-9)


def test_double_integrator_step_matches_integration():
    model = make_model("double_integrator", 0.2, {})
    rng = np.random.default_rng(2)
    for _ in range(5):
        x = rng.normal(size=6)
        u = rng.uniform(-1, 1, size=3)
        exact = rk4(double_integrator_ode, x, u, model.dt, steps=50)
        np.testing.assert_allclose(model.step(x, u)[0], exact, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(model.f(x, u)).ravel(), exact, rtol=0, atol=1e-12)


def test_unicycle_sinc_branch_has_finite_derivatives_at_zero_turn():
    model = make_model("unicycle", 0.1, {})
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    jac = ca.Function("j", [x, u], [ca.jacobian(model.f(x, u), u)])
    value = np.asarray(jac([0, 0, 0.5], [5.0, 0.0]))
    assert np.all(np.isfinite(value))


def test_unicycle_limits_and_turn_radius():
    model = make_model("unicycle", 0.1, {"n_max": 1.2, "v_max": 12.0})
    lb, ub = model.u_bounds
    assert lb.tolist() == [0.0, -1.0] and ub.tolist() == [12.0, 1.0]
    assert model.du_max[0] == 2.0 and np.isinf(model.du_max[1])
    # R_min = V^2 / (g sqrt(n^2 - 1)): at V = 10 m/s the turn rate is bounded by V / R_min
    r_min = 10.0**2 / model.lateral_accel_max
    assert r_min == pytest.approx(100 / (9.81 * np.sqrt(1.2**2 - 1)))
    (expr, low, high), = model.sym_path_constraints(ca.SX.sym("x", 3), ca.SX.sym("u", 2))
    assert high == pytest.approx(model.lateral_accel_max) and low == -high


def test_unicycle_lateral_acceleration_row_is_speed_times_turn_rate():
    model = make_model("unicycle", 0.1, {"n_max": 1.2})
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    (expr, _, _), = model.sym_path_constraints(x, u)
    value = ca.Function("g", [x, u], [expr])([0, 0, 0], [4.0, 0.5])
    assert float(value) == pytest.approx(2.0)


def test_brake_saturates_at_the_limits():
    """The double integrator brakes by -v / dt clipped to +-a_max per axis; the unicycle slows by dv_max
    within [v_min, v_max]."""
    di = make_model("double_integrator", 0.1, {})
    a = di.limits["a_max"]
    assert di.brake(np.array([[0, 0, 0, 10.0, -10.0, 0.05]]), np.zeros((1, 3)))[0].tolist() == [-a, a, -0.5]
    uni = make_model("unicycle", 0.1, {"v_min": 1.0, "v_max": 10.0})
    assert uni.brake(np.zeros((2, 3)), np.array([[1.5, 0.0], [30.0, 0.0]]))[:, 0].tolist() == [1.0, 10.0]


def test_brake_slows_down_within_limits():
    uni = make_model("unicycle", 0.1, {})
    assert uni.brake(np.zeros((1, 3)), np.array([[7.0, 0.5]]))[0].tolist() == [5.0, 0.0]
    di = make_model("double_integrator", 0.2, {})
    a = di.brake(np.array([[0, 0, 0, 2.0, -0.1, 0]]), np.zeros((1, 3)))[0]
    assert a[0] == -1.0 and a[1] == pytest.approx(0.5) and a[2] == 0.0


def test_unicycle_taylor_branch_is_sinc_to_rounding():
    """Near zero turn (|omega dt / 2| < 1e-4) the symbolic step uses 1 - z^2/6; it must agree with the exact
    sin(z)/z to rounding (a wrong coefficient shows at 1e-10 m on a 1 m arc)."""
    model = make_model("unicycle", 0.1, {})
    for omega in (1.8e-3, -1.9e-3):
        x, u = np.array([1.0, -2.0, 0.3]), np.array([10.0, omega])
        np.testing.assert_allclose(np.asarray(model.f(x, u)).ravel(), model.step(x, u)[0], rtol=0, atol=1e-13)


def test_positions_velocities_and_csv_columns():
    uni = make_model("unicycle", 0.1, {})
    states, inputs = np.array([[1.0, 2.0, np.pi / 2], [3.0, -1.0, 0.0]]), np.array([[4.0, 0.5], [2.0, -0.25]])
    np.testing.assert_array_equal(uni.positions(states, np.array([10.0, 20.0])), [[1, 2, 10], [3, -1, 20]])
    np.testing.assert_allclose(uni.velocities(states, inputs), [[0, 4, 0], [2, 0, 0]], atol=1e-15)
    np.testing.assert_array_equal(uni.extra(states, inputs), [[np.pi / 2, 4, 0.5], [0, 2, -0.25]])
    di = make_model("double_integrator", 0.1, {})
    x, a = np.array([[1.0, 2, 3, 4, 5, 6]]), np.array([[0.1, 0.2, 0.3]])
    for got, want in ((di.positions(x, None), [[1, 2, 3]]), (di.velocities(x, a), [[4, 5, 6]]), (di.extra(x, a), a)):
        np.testing.assert_array_equal(got, want)
        got[0, 0] = 99.0  # a copy: the caller's states and inputs stay as they were
    assert x[0, 0] == 1.0 and x[0, 3] == 4.0 and a[0, 0] == 0.1


def test_symbolic_position_and_terminal_rows():
    uni, di = make_model("unicycle", 0.1, {}), make_model("double_integrator", 0.1, {})
    x, alt, u = ca.SX.sym("x", 3), ca.SX.sym("z"), ca.SX.sym("u", 2)
    position = ca.Function("p", [x, alt], [uni.sym_position(x, alt)])
    assert np.asarray(position([1, 2, 3], 7)).ravel().tolist() == [1, 2, 7]
    (row, lb, ub), = uni.sym_terminal(x, u)
    assert float(ca.Function("g", [u], [row])([3.0, 1.0])) == 3.0 and (lb, ub) == (0.0, 0.0)  # V = 0 at the end
    x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    assert np.asarray(ca.Function("p", [x6], [di.sym_position(x6, alt)])([1, 2, 3, 4, 5, 6])).ravel().tolist() == [1, 2, 3]
    (rows, lb, ub), = di.sym_terminal(x6, u3)
    assert np.asarray(ca.Function("g", [x6], [rows])([1, 2, 3, 4, 5, 6])).ravel().tolist() == [4, 5, 6]
    assert lb.tolist() == [0, 0, 0] and ub.tolist() == [0, 0, 0]  # v = 0 at the end


def test_initial_states_rest_at_the_start_facing_the_target():
    uni = make_model("unicycle", 0.1, {})
    start, towards = np.array([[0.0, 2.0, 5.0], [1.0, 1.0, 5.0]]), np.array([[0.0, 3.0, 5.0], [0.0, 0.0, 5.0]])
    np.testing.assert_allclose(uni.initial_states(start, towards), [[0, 2, np.pi / 2], [1, 1, -3 * np.pi / 4]])
    di = make_model("double_integrator", 0.1, {})
    np.testing.assert_array_equal(di.initial_states(start, towards), [[0, 2, 5, 0, 0, 0], [1, 1, 5, 0, 0, 0]])


def test_rest_inputs_are_the_nearest_inputs_to_zero():
    assert make_model("unicycle", 0.1, {"v_min": 1.0}).rest_inputs(2).tolist() == [[1.0, 0.0], [1.0, 0.0]]
    assert make_model("double_integrator", 0.1, {}).rest_inputs(1).tolist() == [[0.0, 0.0, 0.0]]


def test_reach_balls_grow_with_the_limits():
    """Double integrator: centres on the coasting path p0 + v0 t, radii sqrt(3) a_max t^2 / 2; unicycle: the start,
    radii max(|v_min|, |v_max|) dt h."""
    di = make_model("double_integrator", 0.5, {"a_max": 2.0})
    centres, radii = di.reach(np.array([1.0, 0, 0, 2.0, -1.0, 0]), 0.0, 3)
    np.testing.assert_allclose(centres, [[2, -0.5, 0], [3, -1, 0], [4, -1.5, 0]])
    np.testing.assert_allclose(radii, np.sqrt(3) * 2.0 * np.array([0.5, 1.0, 1.5]) ** 2 / 2)
    uni = make_model("unicycle", 0.1, {"v_max": 8.0})
    centres, radii = uni.reach(np.array([1.0, 2.0, 0.3]), 50.0, 2)
    assert centres.tolist() == [[1, 2, 50], [1, 2, 50]]
    np.testing.assert_allclose(radii, [0.8, 1.6])


def test_hover_error_only_when_the_unicycle_cannot_stop():
    assert make_model("unicycle", 0.1, {}).hover_error() is None
    assert make_model("unicycle", 0.1, {"v_min": 2.0}).hover_error() == "v_min = 2 > 0 cannot come to rest"
    assert make_model("unicycle", 0.1, {"v_min": 0.5}).hover_error() == "v_min = 0.5 > 0 cannot come to rest"
    assert make_model("double_integrator", 0.1, {}).hover_error() is None


def test_project_inputs_clips_the_turn_rate_to_the_turn_radius():
    uni = make_model("unicycle", 0.1, {"n_max": 1.2})
    w = uni.lateral_accel_max / 10.0  # 0.65 rad/s at 10 m/s, below omega_max = 1
    got = uni.project_inputs(np.array([[[10.0, 0.9], [10.0, -0.9]], [[0.0, 0.9], [5.0, 0.5]]]))
    np.testing.assert_allclose(got, [[[10.0, w], [10.0, -w]], [[0.0, 0.9], [5.0, 0.5]]])
    assert uni.project_inputs(np.array([[10, 1]])).tolist() == [[10.0, w]]  # integer inputs come back as floats
    slow = make_model("unicycle", 0.1, {"n_max": 1.0001})  # below 1 m/s the bound still divides by |V|
    np.testing.assert_allclose(slow.project_inputs(np.array([[0.5, 0.9]])), [[0.5, slow.lateral_accel_max / 0.5]])


def test_double_integrator_pursuit_is_a_saturated_pd_law():
    """a = 4 (p_ref - p) - 4 v, clipped so that the next velocity stays within v_max, then to a_max (hand-computed)."""
    di = make_model("double_integrator", 0.1, {"a_max": 1.0, "v_max": 2.0})
    far = np.tile([1.0, 0.0, 0.0], (3, 1))
    assert di.pursuit(np.zeros(6), np.zeros(3), far).tolist() == [[1.0, 0.0, 0.0]] * 3  # 4 m/s^2 wanted
    fast = np.array([0.0, 0, 0, 1.95, 0, 0])
    np.testing.assert_allclose(di.pursuit(fast, np.zeros(3), np.array([[100.0, 0, 0]])), [[0.5, 0, 0]])  # v_max binds
    drifting = np.array([0.0, 0, 0, 0, 0.1, 0])
    np.testing.assert_allclose(di.pursuit(drifting, np.zeros(3), np.zeros((1, 3))), [[0, -0.4, 0]])  # damping
    backwards = np.array([0.0, 0, 0, -1.95, 0, 0])
    np.testing.assert_allclose(di.pursuit(backwards, np.zeros(3), np.array([[-100.0, 0, 0]])), [[-0.5, 0, 0]])
    np.testing.assert_allclose(di.pursuit(np.zeros(6), np.zeros(3), np.array([[-100.0, 0, 0]])), [[-1, 0, 0]])  # -a_max
    close = np.array([1.0, 2, 3, 0, 0, 0])  # off the origin, not saturated: 4 (p_ref - p)
    np.testing.assert_allclose(di.pursuit(close, np.zeros(3), np.array([[1.1, 2, 2.95]])), [[0.4, 0, -0.2]])


def test_unicycle_pursuit_turns_toward_the_target_within_every_limit():
    """Hand-computed from u_prev = (5 m/s, 0), heading 0, dt 0.1, dv_max 2, omega_max 1: straight ahead it speeds
    up by dv_max to v_max; close ahead it slows to distance / dt; behind it slows and turns at omega_max; at 60
    degrees with n_max 1.2 the turn radius bounds the turn rate."""
    uni = make_model("unicycle", 0.1, {})
    ahead = np.tile([100.0, 0.0, 5.0], (3, 1))
    np.testing.assert_allclose(uni.pursuit(np.zeros(3), np.array([5.0, 0.0]), ahead), [[7, 0], [9, 0], [10, 0]])
    near = np.array([[0.3, 0.0, 5.0]])
    np.testing.assert_allclose(uni.pursuit(np.zeros(3), np.array([5.0, 0.0]), near), [[3, 0]])
    behind = np.array([[-100.0, 0.0, 5.0]])
    np.testing.assert_allclose(uni.pursuit(np.zeros(3), np.array([5.0, 0.0]), behind), [[3, 1]])
    tight = make_model("unicycle", 0.1, {"n_max": 1.2})
    left = np.array([[50.0, 50.0 * np.sqrt(3.0), 5.0]])
    np.testing.assert_allclose(tight.pursuit(np.zeros(3), np.array([5.0, 0.0]), left), [[7, tight.lateral_accel_max / 7]])
    right = np.array([[50.0, -50.0 * np.sqrt(3.0), 5.0]])
    np.testing.assert_allclose(tight.pursuit(np.zeros(3), np.array([5.0, 0.0]), right), [[7, -tight.lateral_accel_max / 7]])


def test_unicycle_pursuit_off_the_origin_and_at_its_limits():
    """Facing north at (10, 5), a target 45 degrees to the left turns left at full speed-up; a target exactly
    abeam counts as behind (slow down); the speed stays within [v_min, v_max] even when dv_max or distance / dt
    would leave it; at zero speed the turn rate is omega_max, not the turn-radius bound."""
    uni = make_model("unicycle", 0.1, {})
    north = np.array([10.0, 5.0, np.pi / 2])
    np.testing.assert_allclose(uni.pursuit(north, np.array([5.0, 0.0]), np.array([[-40.0, 55.0, 5.0]])), [[7, 1]])
    nearly_ahead = np.array([[5.0, 105.0, 5.0]])  # 0.04996 rad left: turns at error / dt, unsaturated
    np.testing.assert_allclose(uni.pursuit(north, np.array([5.0, 0.0]), nearly_ahead), [[7, np.arctan2(5, 100) / 0.1]])
    np.testing.assert_allclose(uni.pursuit(np.zeros(3), np.array([5.0, 0.0]), np.array([[0.0, 100.0, 5.0]])), [[3, 1]])
    floor = make_model("unicycle", 0.1, {"v_min": 2.0})
    np.testing.assert_allclose(floor.pursuit(np.zeros(3), np.array([2.0, 0.0]), np.array([[0.1, 0.0, 5.0]])), [[2, 0]])
    np.testing.assert_allclose(uni.pursuit(np.zeros(3), np.array([13.0, 0.0]), np.array([[100.0, 0.0, 5.0]])), [[10, 0]])
    slow = make_model("unicycle", 0.1, {"n_max": 1.0001})
    np.testing.assert_allclose(slow.pursuit(np.zeros(3), np.array([0.5, 0.0]), np.array([[-100.0, 0.0, 5.0]])), [[0, 1]])


@pytest.mark.parametrize("name", ["unicycle", "double_integrator"])
@pytest.mark.parametrize("with_drift", [False, True])
def test_rollout_equals_stepping_bit_for_bit(name, with_drift):
    """rollout (the unicycle's without a loop) gives exactly the states of `step` applied H times, each step
    carried by the drift on the positions: the bargaining's blended plans stay the plans the loop flew."""
    model = make_model(name, 0.1, {})
    rng = np.random.default_rng(3)
    lb, ub = model.u_bounds
    x0 = rng.normal(size=(5, model.nx)) * 10
    inputs = rng.uniform(np.maximum(lb, -5), np.minimum(ub, 5), size=(5, 20, model.nu))
    drift = rng.normal(size=(5, 3)) if with_drift else None
    x, expected = x0, [x0]
    for h in range(20):
        x = model.step(x, inputs[:, h])
        if with_drift:
            x[:, :2 if model.planar else 3] += drift[:, :2 if model.planar else 3] * model.dt
        expected.append(x)
    np.testing.assert_array_equal(model.rollout(x0, inputs, drift), np.stack(expected, axis=1))
