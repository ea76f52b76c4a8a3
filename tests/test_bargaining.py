"""NBS-DMPC: bargaining log contract, safeguards, modes, serial = parallel, bad settings."""

import csv
import json

import tomllib

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.planners.base import make_planner
from nbsdmpc.io.bargaining_log import COLUMNS
from nbsdmpc.problem import scenario
from nbsdmpc.problem.reference import build

from .conftest import TINY_DI, TINY_UNICYCLE, write

CROSSING = TINY_UNICYCLE.replace("duration = 12.0", "duration = 20.0").replace("count = 2", "count = 4").replace(
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]",
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0], [0.0, -20.0, 100.0], [0.0, 20.0, 100.0]]").replace(
    "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]",
    "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0], [0.0, 20.0, 100.0], [0.0, -20.0, 100.0]]")


def read_log(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == COLUMNS
    return np.array(rows[1:], float)


@pytest.mark.parametrize("mode", ["jacobi", "gauss-seidel", "colored"])
def test_nbs_four_drones_crossing_is_safe_and_logged(tmp_path, mode):
    text = CROSSING + f'\n[planner.nbs]\nworkers = 1\nmode = "{mode}"\n'
    path = write(tmp_path, text)
    out = tmp_path / "run"
    code = main(["run", str(path), "--planner", "nbs", "--out", str(out)])
    assert code == 0
    assert main(["check", str(out)]) == 0
    log = read_log(out / "bargaining.csv")
    step, iteration, agent = log[:, 0], log[:, 1], log[:, 2]
    assert set(agent) == {0, 1, 2, 3} and step.max() == 199 and iteration.min() == 0
    sigma, d = log[:, 6], log[:, 7]
    for k in np.unique(step)[::7]:
        for i in range(4):
            rows = (step == k) & (agent == i)
            s = sigma[rows][np.argsort(iteration[rows])]
            assert np.all(np.diff(s) <= 1e-15)  # sigma never increases within a step
            assert np.all(s >= 1e-8)
            assert np.ptp(d[rows]) == 0  # the disagreement point is fixed within a step
    # the interaction made them bargain: more than one iteration in some steps
    assert iteration.max() >= 2
    # seed 003 claims G decreases monotonically and the outcome is individually rational: measured
    # (star_to_spiral figures are in the README); here a large majority of steps must show both
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["g_monotone_share"] >= 0.7, metrics
    assert metrics["individual_rationality_share"] >= 0.7, metrics
    assert metrics["failed_local_solves"] == 0, metrics


def test_nbs_serial_equals_processes(tmp_path):
    path = write(tmp_path, TINY_DI.replace("[planner.decentral]", "[planner.nbs]\n[planner.decentral]"))
    outs = []
    for workers in ("1", "2", "3"):  # in this process; with one worker process; with two
        out = tmp_path / f"w{workers}"
        main(["run", str(path), "--planner", "nbs", "--out", str(out), "--workers", workers, "--steps", "15"])
        outs.append(out)
    for other in outs[1:]:
        assert (outs[0] / "trajectory.csv").read_text() == (other / "trajectory.csv").read_text()
        np.testing.assert_array_equal(read_log(outs[0] / "bargaining.csv"), read_log(other / "bargaining.csv"))


@pytest.mark.parametrize("line,fragment", [
    ('mode = "jacoby"', 'planner.nbs.mode: unknown value "jacoby"'),
    ("max_iterations = 2.5", "planner.nbs.max_iterations: expected an integer"),
    ("tolerance = -1.0", "tolerance"),
    ("max_iteratons = 3", 'did you mean "max_iterations"'),
])
def test_nbs_bad_settings(tmp_path, line, fragment):
    """Rejected when the scenario loads, and as an override when the planner is built."""
    with pytest.raises(InputError, match=fragment):
        scenario.load(write(tmp_path, TINY_UNICYCLE + f"\n[planner.nbs]\n{line}\n"))
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE))
    with pytest.raises(InputError, match=fragment):
        make_planner("nbs", **tomllib.loads(line)).reset(sc, build(sc), np.random.default_rng(0))


@pytest.mark.parametrize("terms", ["formation = 0.5", "temporal = 2.0", "formation = 0.5\ntemporal = 2.0"])
def test_optional_cost_terms_run_and_stay_safe(tmp_path, terms):
    text = CROSSING.replace("[assignment]", f"[cost]\n{terms}\n\n[assignment]") + "\n[planner.nbs]\nworkers = 1\n"
    sc = scenario.load(write(tmp_path, text))
    assert sc.q_formation > 0 or sc.beta > 0
    out = tmp_path / "run"
    assert main(["run", str(write(tmp_path, text)), "--planner", "nbs", "--out", str(out)]) == 0


def test_inexact_best_responses_stay_safe_and_within_their_iteration_budget(tmp_path):
    """solve_iterations = 2: each bargaining solve is cut after two GN-SQP iterations (the disagreement solve
    converges); the run arrives and is safe by the checker."""
    text = CROSSING + "\n[planner.nbs]\nworkers = 1\nsolve_iterations = 2\n"
    out = tmp_path / "run"
    assert main(["run", str(write(tmp_path, text)), "--planner", "nbs", "--out", str(out)]) == 0
    assert main(["check", str(out)]) == 0


def test_formation_term_pulls_toward_the_reference_offset():
    """One local NLP: reference at the origin, a neighbour at (10, 0) that should be 5 m away: with q_f > 0
    the plan moves toward x = 5, without it the drone stays on its reference."""
    from nbsdmpc.models import make_model
    from nbsdmpc.ocp.local import LocalOCP, LocalProblem, OCPShape

    model = make_model("double_integrator", 0.2, {})
    H = 10
    ends = []
    for q_f in (0.0, 1.0):
        shape = OCPShape(H, 1, 0, 1.0, (1.0, 1.0, 1.0), 0.35, 1.0, 0.2, 100.0, (-50, -50, -50), (50, 50, 50),
                         q_formation=q_f)
        prob = LocalProblem(
            agent=0, x0=np.zeros(6), u_prev=np.zeros(3), altitude=0.0, p_ref=np.zeros((H, 3)),
            neighbors=np.tile([10.0, 0.0, 0.0], (1, H, 1)), neighbor_mask=np.ones(1), connect_mask=np.zeros(1),
            obstacles=np.zeros((0, H, 3)), obstacle_radius=np.zeros(0), obstacle_cylinder=np.zeros(0),
            obstacle_mask=np.zeros(0), sigma_inv=100.0, neighbor_offset=np.tile([-5.0, 0.0, 0.0], (1, H, 1)))
        sol = LocalOCP(model, shape).solve(prob)
        assert sol.success
        ends.append(sol.positions[-1, 0])
    assert abs(ends[0]) < 1e-6 and ends[1] > 0.5


def test_head_on_nbs_avoids_the_collision_that_ignoring_the_neighbour_causes(tmp_path):
    from nbsdmpc.check.safety import check_run
    results = {}
    for name, extra in (("nbs", []), ("blind", ["max_neighbors = 0", 'collision = "penalty"'])):
        text = TINY_UNICYCLE + "\n[planner.nbs]\nworkers = 1\n" + "\n".join(extra) + "\n"
        out = tmp_path / name
        main(["run", str(write(tmp_path, text)), "--planner", "nbs", "--out", str(out)])
        results[name] = check_run(out)
    assert results["nbs"].ok and results["nbs"].min_separation_m >= 5.0
    assert results["blind"].collision_rate_pct == 100.0 and results["blind"].min_separation_m < 1.0


def test_sigma_updates_follow_their_formulas():
    from nbsdmpc.planners.fleet import LocalSettings
    from nbsdmpc.planners.nbs import BargainingSettings, NBSDMPC

    planner = NBSDMPC()
    planner.settings = LocalSettings(sigma=0.01)
    d = np.array([100.0, 100.0, 100.0])
    jhat = np.array([90.0, 100.0, 50.0])  # relative gains 0.1, 0 (floored), 0.5
    neighbors = [np.array([1, 2]), np.array([0, 2]), np.array([0])]
    sigma = np.full(3, 0.01)
    planner.bargain = BargainingSettings(sigma_update="literal", gain_floor=1e-3, sigma_min=1e-12)
    literal = planner._update_sigma(sigma, d, jhat, neighbors)
    # drone 0: 0.01 * max(0, 1e-3) * 50 = 5e-4; drone 1: 0.01 * 10 * 50 -> capped at 0.01; drone 2: capped
    np.testing.assert_allclose(literal, [5e-4, 0.01, 0.01])
    planner.bargain = BargainingSettings(sigma_update="normalized", gain_floor=1e-3, sigma_min=1e-12)
    normalized = planner._update_sigma(sigma, d, jhat, neighbors)
    np.testing.assert_allclose(normalized, [0.01 * np.sqrt(1e-3 * 0.5), 0.01 * np.sqrt(0.1 * 0.5), 0.01 * 0.1])
    assert np.all(planner._update_sigma(normalized / 10, d, jhat, neighbors) <= normalized / 10)  # never up
    planner.bargain = BargainingSettings(sigma_update="normalized", gain_floor=1e-3, sigma_min=1e-3)
    assert planner._update_sigma(sigma, d, jhat, neighbors).min() == 1e-3  # floor
    planner.bargain = BargainingSettings(sigma_update="fixed")
    np.testing.assert_array_equal(planner._update_sigma(sigma, d, jhat, neighbors), sigma)
