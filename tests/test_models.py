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
