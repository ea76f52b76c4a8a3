"""The Gauss-Newton SQP local solver (nbsdmpc/ocp/gn_sqp.py) against Ipopt on the same NLP, its warm start,
the sum-of-squares form of the costs it relies on, and closed-loop NBS-DMPC runs that use it."""

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from nbsdmpc.check.safety import check_run
from nbsdmpc.cli import main
from nbsdmpc.models import make_model
from nbsdmpc.ocp.gn_sqp import GaussNewtonSQP
from nbsdmpc.ocp.local import LocalOCP, LocalProblem, OCPShape, formulate
from tests.conftest import TINY_DI, TINY_UNICYCLE, write

H = 20


def unicycle_shape(**kw) -> OCPShape:
    return OCPShape(H, 2, 1, 1.0, (0.1, 1.0), 5.0, 1.0, 0.2, 60.0, (-250.0, -250.0, 0.0), (250.0, 250.0, 200.0), **kw)


def di_shape(**kw) -> OCPShape:
    return OCPShape(15, 2, 0, 1.0, (1.0, 1.0, 1.0), 0.35, 2.0, 0.2, 60.0, (-2.0, -2.0, 0.0), (2.0, 2.0, 3.0), **kw)


def problem(model, shape: OCPShape, x0, p_ref, neighbors, *, agent=0, u_prev=None, sigma_inv=100.0, drift=None,
            obstacle=None, new_step=True) -> LocalProblem:
    """A local problem with the given neighbour tracks (M, H, 3) and an optional sphere obstacle."""
    Hs, M, O = shape.horizon, shape.max_neighbors, shape.max_obstacles
    nbr = np.zeros((M, Hs, 3))
    if len(neighbors):
        nbr[: len(neighbors)] = neighbors
    mask = np.zeros(M)
    mask[: len(neighbors)] = 1
    obs = np.zeros((O, Hs, 3))
    obs_mask = np.zeros(O)
    if obstacle is not None:
        obs[0], obs_mask[0] = obstacle, 1
    return LocalProblem(
        agent=agent, x0=np.asarray(x0, float), u_prev=model.rest_inputs(1)[0] if u_prev is None else np.asarray(u_prev, float),
        altitude=100.0, p_ref=np.asarray(p_ref, float), neighbors=nbr, neighbor_mask=mask, connect_mask=np.zeros(M),
        obstacles=obs, obstacle_radius=np.full(O, 3.0), obstacle_cylinder=np.zeros(O), obstacle_mask=obs_mask,
        sigma_inv=sigma_inv, drift=drift, new_step=new_step)


def line(start, end, n) -> np.ndarray:
    return np.linspace(start, end, n + 1)[1:]


def unicycle_problems(model) -> list[LocalProblem]:
    """Head-on conflict (offset 1 m, like the fleet's right-hand bias), a crossing neighbour with an obstacle on the way, a drone in wind, a hard turn."""
    s = unicycle_shape()
    ref = line([-20.0, 0.0, 100.0], [0.0, 0.0, 100.0], H)
    return [
        problem(model, s, [-20.0, 0.0, 0.0], ref, [line([0.0, 1.0, 100.0], [-20.0, 1.0, 100.0], H)], u_prev=[8.0, 0.0]),
        problem(model, s, [-20.0, 0.0, 0.0], ref, [line([-10.0, -10.0, 100.0], [-10.0, 10.0, 100.0], H)],
                u_prev=[6.0, 0.0], obstacle=np.tile([-8.0, 1.0, 100.0], (H, 1))),
        problem(model, s, [-20.0, 0.0, 0.3], ref, [], u_prev=[5.0, 0.2], drift=np.array([2.0, -1.0, 0.0])),
        problem(model, s, [0.0, 0.0, np.pi / 2], line([0.0, 0.0, 100.0], [15.0, -5.0, 100.0], H), [], u_prev=[9.0, 0.0]),
    ]


def di_problems(model) -> list[LocalProblem]:
    """Two double-integrator drones meeting, and one braking hard toward the workspace wall."""
    s = di_shape()
    ref = line([-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], s.horizon)
    return [
        problem(model, s, [-1.0, 0.0, 1.0, 0, 0, 0], ref, [line([1.0, 0.05, 1.0], [-1.0, 0.05, 1.0], s.horizon)],
                sigma_inv=100.0),
        problem(model, s, [1.0, 0.0, 1.0, 1.9, 0.0, 0.0], np.tile([1.5, 0.0, 1.0], (s.horizon, 1)), [],
                sigma_inv=100.0),
    ]


def constraint_violation(model, prob, sol) -> float:
    """Largest violation of the input box, the rate limit, the path constraints and state bounds of a plan."""
    lb, ub = model.u_bounds
    u = sol.inputs
    worst = max(np.max(lb - u), np.max(u - ub), 0.0)
    rates = np.diff(np.vstack([prob.u_prev, u]), axis=0)
    du = model.du_max
    finite = np.isfinite(du)
    worst = max(worst, float(np.max(np.abs(rates[:, finite]) - du[finite], initial=0.0)))
    for h in range(len(u)):
        for expr, low, high in model.sym_path_constraints(ca.DM(sol.states[h]), ca.DM(u[h])):
            value = float(expr)
            worst = max(worst, low - value, value - high)
    xlb, xub = model.x_bounds
    worst = max(worst, float(np.max(xlb - sol.states)), float(np.max(sol.states - xub)))
    return worst


@pytest.mark.parametrize("name", ["unicycle", "double_integrator"])
def test_gn_sqp_matches_ipopt_on_constructed_problems(name):
    model = make_model(name, 0.1 if name == "unicycle" else 0.2, {})
    shape = unicycle_shape() if name == "unicycle" else di_shape()
    problems = unicycle_problems(model) if name == "unicycle" else di_problems(model)
    ipopt, gn = LocalOCP(model, shape), GaussNewtonSQP(model, replace(shape, solver="gn-sqp"))
    for prob in problems:
        a, b = ipopt.solve(prob), gn.solve(prob)
        assert a.success and b.success, (a.status, b.status)
        assert b.status == "converged" and b.iterations >= 1
        assert a.status == "Solve_Succeeded" and a.iterations >= 1  # Ipopt's own word, passed through
        assert abs(b.Jhat - a.Jhat) <= 1e-4 * max(1.0, abs(a.Jhat)), (a.Jhat, b.Jhat)
        assert constraint_violation(model, prob, b) <= 1e-6
        np.testing.assert_allclose(b.states[0], prob.x0)
        # the states are the model's rollout of the inputs (plus the drift carry)
        carry = np.zeros(model.nx)
        if prob.drift is not None:
            carry[: 2 if model.planar else 3] = prob.drift[: 2 if model.planar else 3] * model.dt
        rollout = [b.states[0]]
        for u in b.inputs:
            rollout.append(model.step(rollout[-1], u)[0] + carry)
        np.testing.assert_allclose(b.states, np.array(rollout), atol=1e-9)


def test_gn_sqp_reports_a_conflict_penalty_like_ipopt():
    """On the head-on problem both solvers dodge: penalty small, the plan leaves the line y = 0."""
    model = make_model("unicycle", 0.1, {})
    prob = unicycle_problems(model)[0]
    sol = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp")).solve(prob)
    assert sol.success and np.max(np.abs(sol.positions[:, 1])) > 1.0


def test_warm_start_shifts_the_last_solution_and_saves_iterations():
    model = make_model("unicycle", 0.1, {})
    gn = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp"))
    first = unicycle_problems(model)[1]
    sol = gn.solve(first)
    assert sol.success
    # next control step: the drone flew the first input; the reference and neighbour move on by one step
    x1 = sol.states[1]
    def shifted(a):
        return np.vstack([a[1:], a[-1:]])

    nxt = replace(first, x0=x1, u_prev=sol.inputs[0], p_ref=shifted(first.p_ref),
                  neighbors=np.stack([shifted(n) for n in first.neighbors]),
                  obstacles=np.stack([shifted(o) for o in first.obstacles]))
    guess = gn._initial_guess(nxt)["x"][-gn.nU:].reshape(H, 2)
    np.testing.assert_allclose(guess, shifted(sol.inputs))
    warm = gn.solve(nxt)
    cold = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp")).solve(nxt)
    assert warm.success and cold.success
    assert warm.iterations <= cold.iterations
    assert abs(warm.Jhat - cold.Jhat) <= 1e-4 * max(1.0, abs(cold.Jhat))
    # the same step again (a bargaining iteration) starts from the unshifted solution
    again = gn._initial_guess(replace(nxt, new_step=False))["x"][-gn.nU:].reshape(H, 2)
    np.testing.assert_allclose(again, warm.inputs)


def test_an_iteration_budget_returns_the_best_feasible_iterate():
    """A problem's max_iter (the bargaining's inexact best responses) stops the solve early with its best
    feasible iterate: a success, within every constraint, no better than the converged plan."""
    model = make_model("unicycle", 0.1, {})
    prob = unicycle_problems(model)[0]  # head-on: several iterations to converge
    full = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp")).solve(prob)
    assert full.status == "converged" and full.iterations > 2
    cut = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp")).solve(replace(prob, max_iter=2))
    assert cut.success and cut.iterations == 2 and cut.status.startswith("best feasible iterate"), cut.status
    assert constraint_violation(model, prob, cut) <= 1e-6
    assert full.Jhat <= cut.Jhat + 1e-9


def test_an_infeasible_qp_is_a_failed_solve_not_an_exception():
    """The QP solver raises when it fails (so that its stats are read only then): a plane no plan can reach
    within the horizon gives a failed solve with the QP's status, and a reachable one a converged solve."""
    model = make_model("unicycle", 0.1, {})
    shape = unicycle_shape(solver="gn-sqp", hard=True, plane_slots=1)
    normal = np.zeros((1, H, 3))
    normal[0, :, 0] = 1.0  # n . q >= lower: x >= lower
    prob = replace(problem(model, shape, [0.0, 0.0, 0.0], np.tile([0.0, 0.0, 100.0], (H, 1)), []),
                   plane_normal=normal, plane_lower=np.full((1, H, 2), 50.0))
    solver = GaussNewtonSQP(model, shape)
    failed = solver.solve(prob)
    assert not failed.success and failed.status.startswith("QP failed"), failed.status
    reachable = solver.solve(replace(prob, plane_lower=np.full((1, H, 2), -50.0)))
    assert reachable.success and reachable.status == "converged", reachable.status


def test_stall_rule_is_shared_with_ipopt():
    """A unicycle at rest facing across a far reference, warm-started at rest: V = 0 is stationary (no
    gradient for the heading); the stall rule's retry from the pursuit guess turns it and moves on."""
    model = make_model("unicycle", 0.1, {})
    gn = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp"))
    prob = problem(model, unicycle_shape(), [0.0, 0.0, np.pi / 2], np.tile([60.0, 0.0, 100.0], (H, 1)), [],
                   u_prev=[0.0, 0.0], new_step=False)
    at_rest = np.zeros(gn.nw)
    gn._warm[0] = {"x": at_rest, "lam_x": at_rest, "lam_g": np.zeros(len(gn.lbg))}
    stuck, _ = gn._run(prob, gn.params.pack(prob), gn._warm[0])
    assert gn._stalled(prob, stuck)
    sol = gn.solve(prob)
    assert sol.success and not gn._stalled(prob, sol) and sol.Jhat < stuck.Jhat


def test_pursuit_guess_is_kept_while_start_and_reference_stay():
    """The stall rule's guess is flown once per agent, start and reference: asked again (the bargaining's
    solves of one step) it is the same, as copies; another start gives the law flown from there."""
    model = make_model("unicycle", 0.1, {})
    gn = GaussNewtonSQP(model, unicycle_shape(solver="gn-sqp"))
    prob = problem(model, unicycle_shape(), [0.0, 0.0, np.pi / 2], np.tile([60.0, 0.0, 100.0], (H, 1)), [],
                   u_prev=[0.0, 0.0])
    first = gn._pursuit_guess(prob)
    first["x"][:] = np.nan  # a caller writing into its guess leaves the kept one alone
    again = gn._pursuit_guess(prob)
    fresh = gn._flown_guess(prob, model.pursuit(prob.x0, prob.u_prev, prob.p_ref))
    assert again["x"].tobytes() == fresh["x"].tobytes()
    moved = replace(prob, x0=np.array([1.0, 0.0, np.pi / 2]))
    other = gn._pursuit_guess(moved)
    assert other["x"].tobytes() == gn._flown_guess(moved, model.pursuit(moved.x0, moved.u_prev, moved.p_ref))["x"].tobytes()
    assert other["x"].tobytes() != fresh["x"].tobytes()


@pytest.mark.parametrize("name", ["unicycle", "double_integrator"])
def test_costs_are_sums_of_squares_of_the_residuals(name):
    """J = ||r_J||^2 and P = ||r_P||^2 at random points (weights |p|), with every optional term on."""
    model = make_model(name, 0.1, {})
    shape = replace(unicycle_shape() if name == "unicycle" else di_shape(), q_formation=0.5, beta=0.3)
    form = formulate(model, shape)
    f = ca.Function("f", [form.w, form.p], [form.J, form.P, ca.sumsqr(form.r_J), ca.sumsqr(form.r_P)])
    rng = np.random.default_rng(0)
    p = rng.normal(size=form.p.shape[0]) * 5
    for _ in range(5):
        w = rng.normal(size=form.w.shape[0]) * 5
        J, P, rJ, rP = (float(v) for v in f(w, np.abs(p)))
        assert rJ == pytest.approx(J, rel=1e-12) and rP == pytest.approx(P, rel=1e-12) and P > 0


def test_qp_size_changes_no_bit_of_a_run(tmp_path, monkeypatch):
    """A QP is built every QP_ROWS_STEP rows and the smallest that holds the working set is solved: the unused
    rows are unbounded, and DAQP's solution does not depend on them, bit for bit. Flown with every QP at the
    largest size instead, a head-on swap with hard planes in its working sets has the same trajectory."""
    import nbsdmpc
    from nbsdmpc.ocp import gn_sqp

    scenario = write(tmp_path, TINY_UNICYCLE)
    sized = nbsdmpc.simulate(scenario, "nbs", steps=60, workers=1)
    monkeypatch.setattr(gn_sqp, "QP_ROWS_STEP", 10**6)  # QPs of 0 and of all rows only
    largest = nbsdmpc.simulate(scenario, "nbs", steps=60, workers=1)
    assert sized.states.tobytes() == largest.states.tobytes() and sized.inputs.tobytes() == largest.inputs.tobytes()
    assert sized.metrics["min_separation_m"] < 7.5  # they met: plane rows were in the working sets


@pytest.mark.parametrize("base", [TINY_UNICYCLE, TINY_DI], ids=["unicycle", "double_integrator"])
def test_nbs_run_with_gn_sqp_is_safe_by_the_checker(base, tmp_path):
    text = base + '\n[planner.nbs]\nworkers = 1\nsolver = "gn-sqp"\n'
    out = tmp_path / "run"
    assert main(["run", str(write(tmp_path, text)), "--planner", "nbs", "--out", str(out)]) == 0
    report = check_run(out)
    assert report.ok and report.collision_rate_pct == 0.0


def test_bad_solver_settings_are_one_line_input_errors(tmp_path, capsys):
    for extra, message in (('solver = "fast"', 'planner.nbs.solver: unknown value "fast"'),
                           ('solver = "ipopt"\ncodegen = true', 'planner.nbs.codegen: applies to solver = "gn-sqp" only')):
        path = write(tmp_path, TINY_UNICYCLE + f"\n[planner.nbs]\n{extra}\n")
        assert main(["run", str(path), "--out", str(tmp_path / "out"), "--steps", "1"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert not (tmp_path / "out").exists()


def test_codegen_without_a_compiler_is_an_input_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("nbsdmpc.planners.fleet.compiler", lambda: None)
    path = write(tmp_path, TINY_UNICYCLE + '\n[planner.nbs]\nsolver = "gn-sqp"\ncodegen = true\n')
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "planner.nbs.codegen: needs a C compiler" in err, err


def test_codegen_auto_compiles_long_runs_only(monkeypatch):
    """codegen = "auto" compiles from AUTO_CODEGEN_DRONE_STEPS drone-steps when a compiler exists; on / off /
    true / false choose outright; Ipopt never compiles."""
    from nbsdmpc.planners.fleet import AUTO_CODEGEN_DRONE_STEPS, LocalSettings, compiles
    from nbsdmpc.problem.scenario import load
    from nbsdmpc.studies.bench import antipodal_swap

    short, long = load("antipodal_circle", n_agents=4), antipodal_swap(100)
    assert 4 * round(short.duration / short.dt) < AUTO_CODEGEN_DRONE_STEPS <= 100 * round(long.duration / long.dt)
    monkeypatch.setattr("nbsdmpc.ocp.gn_sqp.shutil.which", lambda name: "/usr/bin/cc")
    settings = LocalSettings.from_table({}, "planner.nbs")[0]
    assert settings.codegen == "auto" and not compiles(settings, short) and compiles(settings, long)
    for table, expected in (({"codegen": True}, True), ({"codegen": "on"}, True), ({"codegen": False}, False),
                            ({"codegen": "off"}, False), ({"solver": "ipopt"}, False)):
        assert compiles(LocalSettings.from_table(table, "planner.nbs")[0], short) is expected, table
    monkeypatch.setattr("nbsdmpc.ocp.gn_sqp.shutil.which", lambda name: None)
    assert not compiles(settings, long)  # no compiler: the virtual machine


@pytest.mark.skipif(__import__("shutil").which("gcc") is None, reason="needs a C compiler")
def test_compiled_solver_matches_the_virtual_machine(tmp_path, monkeypatch):
    """The generated C (codegen) solves the same problems to the same plans as CasADi's virtual machine."""
    monkeypatch.setenv("NBSDMPC_CACHE", str(tmp_path))
    model = make_model("unicycle", 0.1, {})
    shape = replace(unicycle_shape(solver="gn-sqp"), horizon=8, max_neighbors=1, max_obstacles=0)
    vm, cc = GaussNewtonSQP(model, shape), GaussNewtonSQP(model, replace(shape, codegen=True))
    assert list(tmp_path.glob("*.so"))  # compiled and cached
    ref = line([-20.0, 0.0, 100.0], [-12.0, 0.0, 100.0], 8)
    prob = problem(model, shape, [-20.0, 0.0, 0.0], ref, [line([-10.0, 0.5, 100.0], [-18.0, 0.5, 100.0], 8)],
                   u_prev=[8.0, 0.0])
    a, b = vm.solve(prob), cc.solve(prob)
    assert a.success and b.success and a.iterations == b.iterations
    np.testing.assert_allclose(b.states, a.states, atol=1e-9)
    assert b.Jhat == pytest.approx(a.Jhat, rel=1e-9)


def test_temporal_term_is_the_squared_time_gap_to_the_reference():
    """The temporal-alignment term (seed 003) of a plan against its hand-computed value: beta times the sum over
    the horizon of ((|p - waypoint| - |p_ref - waypoint|) / v_ref)^2, so a plan ahead of its reference pays for
    its lead as much as one behind it pays for its lag."""
    from nbsdmpc.ocp.local import LocalCosts

    model = make_model("unicycle", 0.1, {})
    beta, v_ref = 2.0, 5.0
    waypoint = np.tile([30.0, 0.0, 100.0], (H, 1))
    ref = line([0.0, 0.0, 100.0], [10.0, 0.0, 100.0], H)
    prob = replace(problem(model, unicycle_shape(), [0.0, 0.0, 0.0], ref, []), waypoint=waypoint)
    inputs = np.tile([8.0, 0.0], (H, 1))  # 8 m/s against the reference's 5: ahead of schedule
    states = [np.zeros(3)]
    for u in inputs:
        states.append(model.step(states[-1], u)[0])
    states = np.array(states)
    with_term = LocalCosts(model, unicycle_shape(beta=beta, v_ref=v_ref))(prob, states, inputs)[0]
    without = LocalCosts(model, unicycle_shape())(prob, states, inputs)[0]
    pos = model.positions(states[1:], np.full(H, 100.0))
    lead = (np.linalg.norm(pos - waypoint, axis=1) - np.linalg.norm(ref - waypoint, axis=1)) / v_ref
    assert np.all(lead < 0)  # ahead: closer to the waypoint than the reference
    assert np.isclose(with_term - without, beta * np.sum(lead**2), rtol=1e-6)


def test_stall_rule_measures_the_plans_own_motion_against_the_gap():
    """A plan is stalled when its drone is farther than d_safe / 2 from the last reference point and moves by its
    own inputs less than 5 % of that gap over the horizon (the wind's carry H dt drift is not its own)."""
    from types import SimpleNamespace

    from nbsdmpc.ocp.local import WarmStartedOCP

    solver = SimpleNamespace(shape=SimpleNamespace(d_safe=5.0, horizon=20), model=SimpleNamespace(dt=0.1))
    ref = np.zeros((20, 3))
    ref[-1] = [10.0, 0.0, 0.0]

    def stalled(positions, drift=None):
        sol = SimpleNamespace(positions=np.array(positions, float))
        return WarmStartedOCP._stalled(solver, SimpleNamespace(p_ref=ref, drift=drift), sol)

    assert stalled([[0, 0, 0], [0.49, 0, 0], [0.49, 0, 0]])  # all of its 0.49 m in the first step: below 0.5
    assert not stalled([[0, 0, 0], [0.3, 0, 0], [0.51, 0, 0]])
    assert stalled([[0, 0, 0], [1.0, 0, 0], [2.3, 0, 0]], drift=np.array([1.0, 0.0, 0.0]))  # 2 m of it is wind
    assert not stalled([[7.6, 0, 0], [7.6, 0, 0], [7.6, 0, 0]])  # within d_safe / 2 of the reference


def test_initial_guess_starts_from_the_committed_plan_with_zero_or_shifted_multipliers():
    """A new step starts from the committed plan when there is one; the multipliers are zero without a last
    solution (or for a solver that keeps none), else the last ones shifted (bounds) and reused (rows)."""
    from types import SimpleNamespace

    from nbsdmpc.ocp.local import WarmStartedOCP, _shift_duals

    model = make_model("double_integrator", 0.2, {})
    H, nw, ng = 3, 4 * 6 + 3 * 3, 5
    committed = (np.arange(4 * 6, dtype=float).reshape(4, 6), -np.arange(9, dtype=float).reshape(3, 3))
    prob = SimpleNamespace(agent=0, new_step=True, committed=committed, x0=committed[0][0])
    solver = SimpleNamespace(shape=SimpleNamespace(horizon=H), model=model, lbg=np.zeros(ng), nw=nw, duals=True, _warm={})
    guess = WarmStartedOCP._initial_guess(solver, prob)
    np.testing.assert_array_equal(guess["x"], np.concatenate([committed[0].ravel(), committed[1].ravel()]))
    assert guess["lam_x"].tolist() == [0.0] * nw and guess["lam_g"].tolist() == [0.0] * ng
    last = {"x": np.ones(nw), "lam_x": np.arange(nw, dtype=float), "lam_g": np.full(ng, 2.0)}
    solver._warm = {0: last}
    guess = WarmStartedOCP._initial_guess(solver, prob)
    np.testing.assert_array_equal(guess["lam_x"], _shift_duals(last["lam_x"], model.nx, model.nu, H))
    assert guess["lam_g"].tolist() == [2.0] * ng
    solver.duals = False  # GN-SQP keeps no multipliers
    assert WarmStartedOCP._initial_guess(solver, prob)["lam_x"].tolist() == [0.0] * nw


def test_ipopt_resolves_its_own_solution_in_a_few_iterations():
    """The same problem again (not a new step) starts from the last primal and dual solution
    (warm_start_init_point): 3 Ipopt iterations instead of 24 cold, the same optimum."""
    model = make_model("unicycle", 0.1, {})
    ipopt = LocalOCP(model, unicycle_shape())
    prob = unicycle_problems(model)[0]
    cold = ipopt.solve(prob)
    warm = ipopt.solve(replace(prob, new_step=False))
    assert warm.success and warm.iterations <= 5 < cold.iterations
    assert abs(warm.Jhat - cold.Jhat) <= 1e-5 * abs(cold.Jhat)


def test_connectivity_term_is_the_squared_excess_over_d_com():
    """keep_connected: a drone held at the origin with a neighbour 70 m away (d_com 60 m) pays
    sum_h (70 - 60)^2 in P, and nothing for a neighbour it need not stay near (connect_mask 0)."""
    from nbsdmpc.ocp.local import LocalCosts

    model = make_model("unicycle", 0.1, {})
    shape = unicycle_shape(keep_connected=True)
    assert shape.d_com == 60.0
    far = np.tile([70.0, 0.0, 100.0], (H, 1))
    prob = problem(model, shape, [0.0, 0.0, 0.0], np.tile([0.0, 0.0, 100.0], (H, 1)), [far])
    states, inputs = np.zeros((H + 1, 3)), np.zeros((H, 2))
    costs = LocalCosts(model, shape)
    assert costs(prob, states, inputs)[1] == pytest.approx(0.0, abs=1e-9)
    linked = replace(prob, connect_mask=np.array([1.0, 0.0]))
    assert costs(linked, states, inputs)[1] == pytest.approx(H * 10.0**2, rel=1e-9)


def test_temporal_term_is_finite_where_the_reference_reaches_its_waypoint():
    """At the last step the reference sits on its waypoint (distance 0): the term stays finite and equals
    beta (|p - waypoint| / v_ref)^2 there (the 1e-9 under the root keeps it and its gradient defined)."""
    from nbsdmpc.ocp.local import LocalCosts

    model = make_model("unicycle", 0.1, {})
    ref = line([0.0, 0.0, 100.0], [10.0, 0.0, 100.0], H)
    prob = replace(problem(model, unicycle_shape(), [0.0, 0.0, 0.0], ref, []), waypoint=np.tile(ref[-1], (H, 1)))
    states, inputs = np.zeros((H + 1, 3)), np.zeros((H, 2))  # the drone stays at the start
    beta, v_ref = 2.0, 5.0
    with_term = LocalCosts(model, unicycle_shape(beta=beta, v_ref=v_ref))(prob, states, inputs)[0]
    without = LocalCosts(model, unicycle_shape())(prob, states, inputs)[0]
    lag = (10.0 - np.linalg.norm(ref - ref[-1], axis=1)) / v_ref
    assert np.isfinite(with_term) and with_term - without == pytest.approx(beta * np.sum(lag**2), rel=1e-6)
