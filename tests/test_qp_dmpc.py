"""QP DMPC (on-demand soft / hard collision rows) and BVC on tiny double-integrator scenarios."""

from dataclasses import replace

import numpy as np
import pytest

from baselines.bvc import BVC
from baselines.qp_dmpc import QPDMPC, Prediction
from nbsdmpc.errors import InputError
from nbsdmpc.io import rundir
from nbsdmpc.ocp.local import LocalSolution
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import reference, scenario
from nbsdmpc.sim.closed_loop import simulate
from nbsdmpc.sim.plant import initial_conditions

from .conftest import TINY_DI, TINY_UNICYCLE, write

# four drones on the corners of a square fly to the opposite corners: all meet near the centre
CROSSING = TINY_DI.replace(
    'start = { pattern = "random", separation = 0.75 }',
    'start = { pattern = "points", positions = [[-1.2, -1.2, 1.5], [1.2, -1.1, 1.5], [1.1, 1.2, 1.5], '
    '[-1.2, 1.1, 1.5]] }').replace(
    'formation = { pattern = "random", separation = 0.75 }',
    'formation = { pattern = "points", positions = [[1.2, 1.2, 1.5], [-1.2, 1.1, 1.5], [-1.1, -1.2, 1.5], '
    '[1.2, -1.1, 1.5]] }').replace("duration = 10.0", "duration = 12.0") + '[assignment]\nmethod = "fixed"\n'

# two drones swap places, 0.1 m off head-on (BVC deadlocks on the 3- and 4-drone crossings: see README)
SWAP = TINY_DI.replace("count = 4", "count = 2").replace(
    'start = { pattern = "random", separation = 0.75 }',
    'start = { pattern = "points", positions = [[-1.2, 0.0, 1.5], [1.2, 0.1, 1.5]] }').replace(
    'formation = { pattern = "random", separation = 0.75 }',
    'formation = { pattern = "points", positions = [[1.2, 0.0, 1.5], [-1.2, 0.1, 1.5]] }').replace(
    "duration = 10.0", "duration = 16.0") + '[assignment]\nmethod = "fixed"\n'

# two drones 0.38 m apart (d_safe 0.35, constraint radius 0.42): no QP can separate them in one step
TOO_CLOSE = TINY_DI.replace("count = 4", "count = 2").replace(
    'start = { pattern = "random", separation = 0.75 }',
    'start = { pattern = "points", positions = [[0.0, 0.0, 1.5], [0.38, 0.0, 1.5]] }').replace(
    'formation = { pattern = "random", separation = 0.75 }',
    'formation = { pattern = "points", positions = [[0.0, 1.0, 1.5], [0.38, 1.0, 1.5]] }').replace(
    "duration = 10.0", "duration = 2.0") + '[assignment]\nmethod = "fixed"\n'


def run(tmp_path, text, planner, steps=None, **options):
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner(planner, **options), progress=False, n_steps=steps)
    return sc, result


@pytest.mark.parametrize("planner, text", [("qp-dmpc", CROSSING), ("qp-dmpc-hard", CROSSING), ("qp-dmpc", SWAP),
                                           ("bvc", SWAP)], ids=["qp-dmpc-4", "hard-4", "qp-dmpc-2", "bvc-2"])
def test_crossing_reaches_goals_without_collision(tmp_path, planner, text):
    sc, result = run(tmp_path, text, planner)
    values, report = rundir.write(result, tmp_path / "run")  # the continuous-time checker
    assert report.ok, [v.describe() for v in report.violations]
    assert values["min_separation_m"] >= sc.d_safe
    assert np.all(np.linalg.norm(result.positions[-1] - result.references[-1], axis=1) < sc.goal_tolerance)
    assert values["success"] and values["solver_failures"] == 0


def test_prediction_matches_the_model_step(tmp_path):
    sc = scenario.load(write(tmp_path, TINY_DI))
    model = sc.make_model()
    pred = Prediction.of(model, 5)
    x0, U = np.array([0.1, -0.2, 1.0, 0.5, 0.0, -0.3]), np.random.default_rng(0).uniform(-1, 1, (5, 3))
    x, expected = x0[None], []
    for u in U:
        x = model.step(x, u[None])
        expected.append(x[0, :3])
    assert np.allclose(pred.A0 @ x0 + pred.Lam @ U.ravel(), np.concatenate(expected))


def _planner_for(tmp_path, text, cls=QPDMPC):
    sc = scenario.load(write(tmp_path, text))
    planner = cls()
    planner.reset(sc, reference.build(sc), np.random.default_rng(0))
    return planner


def test_on_demand_rows_only_for_predicted_conflicts(tmp_path):
    planner = _planner_for(tmp_path, CROSSING)
    K = planner.K
    t = np.linspace(0.0, 1.0, K + 1)[None, :, None]
    far = np.concatenate([np.array([-1.5, 0.0, 1.5]) + t * [0.0, 1.0, 0.0],
                          np.array([1.5, 0.0, 1.5]) + t * [0.0, 1.0, 0.0],
                          np.array([0.0, -1.5, 1.5]) + t * [1.0, 0.0, 0.0],
                          np.array([0.0, 1.5, 1.5]) + t * [-1.0, 0.0, 0.0]])
    assert all(len(r.steps) == 0 for r in planner.collision_rows(far))
    head_on = far.copy()  # drones 0 and 1 now fly along x towards each other and meet at t = 0.5
    head_on[0] = np.array([-1.0, 0.05, 1.5]) + t[0] * [2.0, 0.0, 0.0]
    head_on[1] = np.array([1.0, -0.05, 1.5]) + t[0] * [-2.0, 0.0, 0.0]
    rows = planner.collision_rows(head_on)
    assert [len(r.steps) for r in rows] == [1, 1, 0, 0]
    xi = np.linalg.norm((head_on[0, 1:] - head_on[1, 1:]) / planner.theta, axis=1)
    first = int(np.argmax(xi < planner.radius)) + 1
    assert rows[0].steps[0] == rows[1].steps[0] == first
    # the row is the tangent plane: the previous prediction of drone 0 violates it, a point r away does not
    nu, rho = rows[0].normals[0], rows[0].rho[0]
    p_j = head_on[1, first]
    assert nu @ head_on[0, first] < rho
    away = p_j + planner.theta * nu / np.linalg.norm(planner.theta * nu) * planner.radius
    assert nu @ away >= rho - 1e-9


def _rows_one_by_one(planner, predictions):
    """Drone i's on-demand rows computed plainly: every other drone, first conflict step, the nearest conflicts."""
    out = []
    for i in range(len(predictions)):
        found = []
        for j in range(len(predictions)):
            xi = np.linalg.norm((predictions[i, 1:] - predictions[j, 1:]) / planner.theta, axis=1)
            if j != i and np.any(xi < planner.radius):
                h = int(np.argmax(xi < planner.radius))
                found.append((h, xi[h], j))
        found.sort()
        rows = []
        for h, x, j in found[: planner.max_rows]:
            nu = (predictions[i, h + 1] - predictions[j, h + 1]) / planner.theta**2 / max(x, 1e-9)
            rows.append((h + 1, nu, planner.radius - x + nu @ predictions[i, h + 1], x))
        out.append(rows)
    return out


def test_fleet_rows_equal_the_rows_found_drone_by_drone(tmp_path):
    """30 drones with random straight plans in a 2 m box (many conflicts, more than max_constraints for some): the
    vectorized search over the fleet finds each drone's rows exactly as a drone-by-drone search does."""
    planner = _planner_for(tmp_path, CROSSING)
    planner.max_rows = 3
    rng = np.random.default_rng(4)
    t = np.linspace(0.0, 1.0, planner.K + 1)[None, :, None]
    predictions = rng.uniform(-1.0, 1.0, (30, 1, 3)) + t * rng.uniform(-1.0, 1.0, (30, 1, 3))
    predictions[7] = predictions[3]  # two identical plans: the push-apart rule
    expected = _rows_one_by_one(planner, predictions)
    rows = planner.collision_rows(predictions)
    assert max(len(r) for r in expected) == 3 and min(len(r) for r in expected) < 3
    for got, want in zip(rows, expected):
        assert len(got.steps) == len(want)
        for m, (step, nu, rho, x) in enumerate(want):
            if x < 1e-6:
                assert got.steps[m] == step and got.scale[m] > 0
                continue
            assert got.steps[m] == step and got.scale[m] == pytest.approx(x, abs=1e-12)
            np.testing.assert_allclose(got.normals[m], nu, atol=1e-12)
            assert got.rho[m] == pytest.approx(rho, abs=1e-12)


def test_a_batch_of_qps_is_solved_as_each_alone(tmp_path, monkeypatch):
    """The batched path (assembly, DAQP, read-out) over more drones than one chunk gives what one QP at a time
    gives, with any mix of row counts."""
    from baselines import qp_dmpc

    monkeypatch.setattr(qp_dmpc, "BATCH", 3)
    planner = _planner_for(tmp_path, CROSSING)
    qp = planner.shape.build()
    rng = np.random.default_rng(1)
    problems = []
    for i in range(7):
        x0 = np.concatenate([rng.uniform(-1.0, 1.0, 2), [1.5], rng.uniform(-0.5, 0.5, 3)])
        n = i % 4  # 0..3 rows
        normals = rng.normal(size=(n, 3))
        problems.append(qp_dmpc.QPProblem(i, x0, rng.uniform(-0.5, 0.5, 3), np.tile(rng.uniform(-1.0, 1.0, 3), (planner.K, 1)),
                                          rng.integers(1, planner.K + 1, n), normals, rng.uniform(-1.0, 0.0, n),
                                          np.ones(n)))
    together = qp.solve_batch(problems)
    alone = [qp.solve(p) for p in problems]
    q = qp.assemble(problems)
    for i, p in enumerate(problems):
        one = qp.assemble([p])
        for name in ("g", "A", "lba", "uba", "lbx", "ubx"):
            np.testing.assert_allclose(getattr(q, name)[i], getattr(one, name)[0], rtol=1e-14)  # BLAS round-off
        assert together[i].success and alone[i].success
        np.testing.assert_allclose(together[i].inputs, alone[i].inputs, atol=1e-10)
        np.testing.assert_allclose(together[i].positions, alone[i].positions, atol=1e-10)
        assert together[i].J == pytest.approx(alone[i].J, rel=1e-12)
        assert together[i].P == pytest.approx(alone[i].P, abs=1e-9)  # slack
    assert any(s.P > 0 for s in together)  # some rows needed their slack


def test_rows_appear_in_the_run_only_when_drones_meet(tmp_path):
    planner = make_planner("qp-dmpc")
    sc = scenario.load(write(tmp_path, CROSSING))
    counts = []
    ref = reference.build(sc)
    planner.reset(sc, ref, np.random.default_rng(0))
    x, u = initial_conditions(sc, planner.model, ref)
    for k in range(30):
        u, _ = planner.step(k, x, u)
        x = planner.model.step(x, u)
        counts.append(planner.active_rows.copy())
    planner.close()
    counts = np.array(counts)
    assert counts[0].sum() == 0  # no previous plans: nothing predicted at the first step
    assert counts.sum() > 0 and counts[-1].sum() == 0  # rows while they meet, none once past


def test_hard_variant_stays_feasible_where_drones_start_too_close(tmp_path):
    """Planes between committed plans keep the gap the drones have (b = |r*| / 2): feasible, never closer."""
    sc, hard = run(tmp_path, TOO_CLOSE, "qp-dmpc-hard", steps=6)
    assert sum(i.failed_solves + i.solver_failures for i in hard.infos) == 0
    gaps = np.linalg.norm(hard.positions[:, 0] - hard.positions[:, 1], axis=1)
    assert np.all(gaps >= 0.38 - 1e-6)
    _, soft = run(tmp_path, TOO_CLOSE, "qp-dmpc", steps=3)
    assert sum(i.failed_solves for i in soft.infos) == 0
    assert not np.allclose(soft.inputs[0], 0.0)  # the soft rows push the two apart


def _hard_after(tmp_path, steps, **overrides):
    """A qp-dmpc-hard planner on CROSSING after `steps` steps, the states before and after the last one."""
    sc = scenario.load(write(tmp_path, CROSSING))
    planner = make_planner("qp-dmpc-hard", **overrides)
    ref = reference.build(sc)
    planner.reset(sc, ref, np.random.default_rng(0))
    x, u = initial_conditions(sc, planner.model, ref)
    before = x
    for k in range(steps):
        u, info = planner.step(k, x, u)
        before, x = x, planner.model.step(x, u)
    return planner, before, x, info


def test_hard_rows_hold_for_the_committed_plan_and_plans_end_at_rest(tmp_path):
    planner, before, x, info = _hard_after(tmp_path, 12)
    assert info.failed_solves == 0 and info.rejected == 0
    v_end = before[:, 3:] + planner.scenario.dt * planner.plans.inputs.sum(axis=1)  # v(K) = v0 + dt Σ u
    assert np.allclose(v_end, 0.0, atol=1e-6)
    committed = planner.plans.shifted(x)
    collision, obstacle = planner.rows(12, committed)
    for i, rows in enumerate(collision):
        assert len(rows.steps) == 3 * (2 * planner.K - 1)  # 3 neighbours, 2K - 1 rows each
        assert np.all(np.einsum("mk,mk->m", rows.normals, committed[i, rows.steps]) >= rows.rho - 1e-9)
    planner.close()


def test_hard_rejects_a_plan_across_the_plane_to_a_drone_outside_its_qp(tmp_path):
    planner, _, x, _ = _hard_after(tmp_path, 1, max_constraints=1)
    committed = planner.plans.shifted(x)
    planner.rows(1, committed)  # this step's neighbour tree
    far = int(np.argmax(np.linalg.norm(committed[:, 0] - committed[0, 0], axis=1)))  # not drone 0's QP neighbour
    path = committed[0, :1] + np.linspace(0, 1, planner.K + 1)[:, None] * (committed[far, 0] - committed[0, 0])
    through = LocalSolution(0, True, "", np.zeros((planner.K + 1, 6)), np.zeros((planner.K, 3)), path, 0.0, 0.0,
                            0.0, 0.0, 1)
    stays = replace(through, agent=far, positions=committed[far])
    checked, rejected = planner.checked([through, stays])
    planner.close()
    assert rejected == 1 and not checked[0].success and checked[0].status == "missed a plane" and checked[1].success


def test_bvc_right_hand_detours_resolve_an_exact_head_on_swap(tmp_path, monkeypatch):
    """Exactly head-on, both BVC drones stop at their cell faces (1.41 m short, a symmetric deadlock);
    with the deadlock rule's right-hand detours (on for bvc) they pass and arrive."""
    text = SWAP.replace("[1.2, 0.1, 1.5]]", "[1.2, 0.0, 1.5]]").replace("[-1.2, 0.1, 1.5]]", "[-1.2, 0.0, 1.5]]")
    assert text != SWAP
    sc, result = run(tmp_path, text, "bvc")
    assert sum(i.detours for i in result.infos) > 0
    assert np.all(np.linalg.norm(result.positions[-1] - result.references[-1], axis=1) < sc.goal_tolerance)
    monkeypatch.setattr(BVC, "detour", False)
    _, stuck = run(tmp_path, text, "bvc")
    assert np.all(np.linalg.norm(stuck.positions[-1] - stuck.references[-1], axis=1) > 1.0)


def test_bvc_keeps_two_drones_in_their_cells(tmp_path):
    text = CROSSING.replace("count = 4", "count = 2").replace(
        ", [1.1, 1.2, 1.5], [-1.2, 1.1, 1.5]]", "]").replace(", [-1.1, -1.2, 1.5], [1.2, -1.1, 1.5]]", "]")
    sc = scenario.load(write(tmp_path, text))
    planner = BVC()
    result = simulate(sc, planner, progress=False, n_steps=40)
    theta, r = np.array([1.0, 1.0, sc.downwash]), planner.radius
    for k, info in enumerate(result.infos):
        q = result.positions[k] / theta
        n = (q[1] - q[0]) / np.linalg.norm(q[1] - q[0])
        mid = n @ (q[0] + q[1]) / 2
        plan = info.predictions / theta  # (2, K+1, 3), the plans made at step k
        assert np.all(plan[0, 1:] @ n <= mid - r / 2 + 1e-6)
        assert np.all(plan[1, 1:] @ n >= mid + r / 2 - 1e-6)


def test_reproducible_and_serial_equals_processes(tmp_path):
    _, a = run(tmp_path, CROSSING, "qp-dmpc", steps=25)
    _, b = run(tmp_path, CROSSING, "qp-dmpc", steps=25)
    _, c = run(tmp_path, CROSSING, "qp-dmpc", steps=25, workers=2)
    assert np.array_equal(a.states, b.states)
    assert np.allclose(a.states, c.states, atol=1e-12)


def test_bad_settings_and_nonlinear_model_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="solver"):
        run(tmp_path, TINY_DI, "qp-dmpc", steps=1, solver="gurobi")
    with pytest.raises(InputError, match="linear model"):
        run(tmp_path, TINY_UNICYCLE, "bvc", steps=1)
    with pytest.raises(InputError, match="faults.comm_loss"):
        run(tmp_path, CROSSING + "[faults]\ncomm_loss = 0.1\n", "qp-dmpc", steps=1)
    with pytest.raises(InputError, match="cost.temporal"):
        run(tmp_path, CROSSING + "[cost]\ntemporal = 1.0\n", "bvc", steps=1)


@pytest.mark.parametrize("planner", ["qp-dmpc", "qp-dmpc-hard"])
def test_daqp_direct_solves_what_casadis_daqp_plugin_solves(tmp_path, planner, monkeypatch):
    """Every QP of 30 steps of the 4-drone crossing, solved by DAQP through its own interface (the default) and
    through CasADi's conic plugin for DAQP: the same solution to 1e-8."""
    import casadi as ca

    from baselines import qp_dmpc

    seen, solve_batch = [], qp_dmpc.LocalQP.solve_batch

    def both(self, problems):
        out = solve_batch(self, problems)
        q = self.assemble(problems)
        plugin = ca.conic("qp", "daqp", {"h": self.H_sp, "a": self.A_sp}, {"error_on_fail": False})
        for i, solution in enumerate(out):
            z = plugin(h=ca.DM(self.H_sp, self.H_vals), g=q.g[i], a=ca.DM(self.A_sp, q.A[i][self.A_rows, self.A_cols]),
                       lba=q.lba[i], uba=q.uba[i], lbx=q.lbx[i], ubx=q.ubx[i])["x"]
            seen.append((solution.inputs.ravel(), np.array(z).ravel()[: self.nU], plugin.stats()["success"],
                         solution.success))
        return out

    monkeypatch.setattr(qp_dmpc.LocalQP, "solve_batch", both)
    run(tmp_path, CROSSING, planner, steps=30)
    assert len(seen) == 4 * 30
    for direct, plugin, ok_plugin, ok_direct in seen:
        assert ok_plugin == ok_direct
        np.testing.assert_allclose(direct, plugin, atol=1e-8)
