"""Obstacles and formation keeping in the QP planners (qp-dmpc on demand, bvc at every step; seed 000)."""

import dataclasses

import numpy as np
import pytest

from baselines.bvc import BVC
from baselines.qp_dmpc import QPDMPC, QPProblem
from nbsdmpc.io import rundir
from nbsdmpc.planners.base import make_planner
from nbsdmpc.planners.fleet import obstacle_tracks
from nbsdmpc.problem import reference, scenario
from nbsdmpc.sim.closed_loop import simulate
from nbsdmpc.sim.plant import initial_conditions

from .conftest import TINY_DI, write

# one drone flies along y from (0, -1.6) to (0, 1.6); a pole (vertical cylinder) stands 5 cm off its line
PAST_A_POLE = TINY_DI.replace("count = 4", "count = 1").replace(
    'start = { pattern = "random", separation = 0.75 }', 'start = { pattern = "points", positions = [[0.0, -1.6, 1.5]] }'
).replace('formation = { pattern = "random", separation = 0.75 }',
          'formation = { pattern = "points", positions = [[0.0, 1.6, 1.5]] }').replace(
    "duration = 10.0", "duration = 16.0") + '''[[obstacles]]
shape = "cylinder"
center = [0.05, 0.0, 0.0]
radius = 0.3
'''
# the same drone and a sphere that crosses its line on a scripted path (0.5 m/s) just when it passes
MOVING = PAST_A_POLE.split("[[obstacles]]")[0] + '''[[obstacles]]
shape = "sphere"
radius = 0.3
path = [[0.0, -1.4, 0.0, 1.5], [5.6, 1.4, 0.0, 1.5], [16.0, 1.4, 0.0, 1.5]]
'''


def _reset(tmp_path, text, cls):
    sc = scenario.load(write(tmp_path, text))
    planner = cls()
    planner.reset(sc, reference.build(sc), np.random.default_rng(0))
    return sc, planner


def test_obstacle_row_only_when_the_plan_enters_the_pole(tmp_path):
    sc, planner = _reset(tmp_path, PAST_A_POLE, QPDMPC)
    K, R = planner.K, planner.obstacle_radius[0]
    assert R == pytest.approx(0.3 + planner.settings.margin * sc.d_safe)
    tracks = obstacle_tracks(sc, 0, K)
    s = np.linspace(0.0, 1.0, K + 1)[:, None]
    far = (np.array([1.2, -1.6, 1.5]) + s * [0.0, 3.2, 0.0])[None]  # 1.15 m beside the pole
    assert len(planner.obstacle_rows(far, tracks)[0].steps) == 0
    through = (np.array([0.0, -1.6, 2.5]) + s * [0.0, 3.2, 0.0])[None]  # straight through it, 1 m higher
    rows = planner.obstacle_rows(through, tracks)[0]
    horizontal = np.linalg.norm(through[0, 1:, :2] - [0.05, 0.0], axis=1)
    first = int(np.argmax(horizontal < R)) + 1
    assert list(rows.steps) == [first]  # one row, at the first predicted violation
    nu, rho = rows.normals[0], rows.rho[0]
    assert nu[2] == 0.0  # a vertical cylinder: horizontal distance, a vertical plane
    assert nu @ through[0, first] < rho  # the old plan violates the row
    edge = np.array([0.05, 0.0, 2.5]) + nu * R
    assert nu @ edge == pytest.approx(rho)  # the row is the tangent plane of the R_o cylinder


def test_moving_obstacle_rows_follow_its_scripted_path(tmp_path):
    sc, planner = _reset(tmp_path, MOVING, QPDMPC)
    K = planner.K
    k = 4  # t = 0.8 s: the sphere is at x = -1.0, moving at +0.5 m/s
    tracks = obstacle_tracks(sc, k, K)
    assert np.allclose(tracks[0, :, 0], -1.4 + 0.5 * (k + np.arange(1, K + 1)) * sc.dt)
    hover = np.tile([0.3, 0.0, 1.5], (1, K + 1, 1))  # a drone hovering on the sphere's path ahead of it
    rows = planner.obstacle_rows(hover, tracks)[0]
    gap = np.linalg.norm(hover[0, 1:] - tracks[0], axis=1)
    assert list(rows.steps) == [int(np.argmax(gap < planner.obstacle_radius[0])) + 1]
    h = rows.steps[0] - 1
    assert rows.rho[0] == pytest.approx(rows.normals[0] @ tracks[0, h] + planner.obstacle_radius[0])


def test_obstacle_rows_appear_in_the_run_only_near_the_pole(tmp_path):
    sc, planner = _reset(tmp_path, PAST_A_POLE, QPDMPC)
    x, u = initial_conditions(sc, planner.model, planner.reference)
    counts, gaps = [], []
    for k in range(sc.n_steps):
        u, _ = planner.step(k, x, u)
        x = planner.model.step(x, u)
        counts.append(int(planner.active_obstacle_rows[0]))
        gaps.append(float(np.linalg.norm(x[0, :2] - [0.05, 0.0])))
    planner.close()
    counts, gaps = np.array(counts), np.array(gaps)
    assert counts[0] == 0 and counts.sum() > 0 and counts[-20:].sum() == 0  # none at rest, none once past
    assert np.all(gaps[counts > 0] < 2.0)  # rows only while the pole is within a horizon's reach


@pytest.mark.parametrize("planner", ["qp-dmpc", "qp-dmpc-hard", "bvc"])
@pytest.mark.parametrize("text", [PAST_A_POLE, MOVING], ids=["pole", "moving"])
def test_single_drone_flies_past_the_obstacle(tmp_path, planner, text):
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner(planner), progress=False)
    values, report = rundir.write(result, tmp_path / "run")  # the continuous-time checker
    assert report.ok, [v.describe() for v in report.violations]
    assert values["min_obstacle_clearance_m"] >= 0.0
    assert values["success"] and values["solver_failures"] == 0
    if text == PAST_A_POLE:  # the straight line runs through the pole: the planner went round it
        line = np.linspace(sc.starts[0], result.references[-1, 0], 400)
        assert (np.linalg.norm(line[:, :2] - [0.05, 0.0], axis=1) < 0.3).any()


def test_bvc_plans_stay_outside_the_obstacle_at_every_step(tmp_path):
    sc = scenario.load(write(tmp_path, PAST_A_POLE))
    planner = BVC()
    result = simulate(sc, planner, progress=False, n_steps=40)
    R = planner.obstacle_radius[0]
    for k, info in enumerate(result.infos):  # info.predictions: the plans made at step k, steps k..k+K
        horizontal = np.linalg.norm(info.predictions[0, 1:, :2] - [0.05, 0.0], axis=1)
        assert np.all(horizontal >= R - 1e-6), k
        assert np.linalg.norm(result.positions[k + 1, 0, :2] - [0.05, 0.0]) >= R - 1e-6


def test_formation_term_is_the_seed_000_cost(tmp_path):
    """The QP's cost changes between two input sequences exactly as q_f Σ_h ||p(h) - p̂_j(h) - d_ij(h)||² does."""
    text = TINY_DI.replace("count = 4", "count = 2") + "[cost]\nformation = 0.7\n"
    _, planner = _reset(tmp_path, text, QPDMPC)
    planner.close()
    assert planner.formation_neighbors == 1 and planner.shape.q_formation == 0.7
    with_term, without = planner.shape.build(), dataclasses.replace(planner.shape, q_formation=0.0).build()
    K, pred, rng = with_term.K, with_term.pred, np.random.default_rng(1)
    target = rng.normal(size=(K, 3))  # p̂_j + d_ij at steps 1..K
    x0 = np.array([0.2, -0.1, 1.5, 0.3, 0.0, 0.0])
    problem = QPProblem(0, x0, np.zeros(3), rng.normal(size=(K, 3)), np.zeros(0, int), np.zeros((0, 3)),
                        np.zeros(0), np.zeros(0), formation=target)

    def seed_term(U):
        return 0.7 * np.sum(((pred.A0 @ x0 + pred.Lam @ U).reshape(K, 3) - target) ** 2)

    U1, U2 = rng.normal(size=3 * K), rng.normal(size=3 * K)
    added = (with_term.cost(problem, U1) - with_term.cost(problem, U2)) - (without.cost(problem, U1)
                                                                          - without.cost(problem, U2))
    assert added == pytest.approx(seed_term(U1) - seed_term(U2), rel=1e-9)
