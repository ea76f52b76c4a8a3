"""SCP baselines: a symmetric crossing solved to the goals with no collision by the independent checker."""

import numpy as np
import pytest

from nbsdmpc.errors import InputError
from nbsdmpc.io import rundir
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate
from tests.conftest import TINY_DI, TINY_UNICYCLE, write

SQUARE = [[-1.5, 0.0, 1.5], [1.5, 0.0, 1.5], [0.0, -1.5, 1.5], [0.0, 1.5, 1.5]]
SWAPPED = [[1.5, 0.0, 1.5], [-1.5, 0.0, 1.5], [0.0, 1.5, 1.5], [0.0, -1.5, 1.5]]


def crossing_toml(n: int) -> str:
    """n = 2: a head-on swap; n = 4: two swaps across each other; every straight path meets at 0."""
    return (TINY_DI
            .replace('start = { pattern = "random", separation = 0.75 }',
                     f'start = {{ pattern = "points", positions = {SQUARE[:n]} }}')
            .replace('formation = { pattern = "random", separation = 0.75 }',
                     f'formation = {{ pattern = "points", positions = {SWAPPED[:n]} }}')
            .replace("count = 4", f"count = {n}")
            .replace("[planner.decentral]", '[assignment]\nmethod = "fixed"\n\n[planner.decentral]'))


@pytest.fixture
def crossing(tmp_path):
    return write(tmp_path, crossing_toml(4), "crossing.toml")


@pytest.mark.parametrize("name", ["scp", "dec-scp"])
@pytest.mark.parametrize("n", [2, 4])
def test_crossing_reaches_goals_without_collision(tmp_path, name, n):
    sc = scenario.load(write(tmp_path, crossing_toml(n), "crossing.toml"))
    planner = make_planner(name)
    result = simulate(sc, planner, progress=False)
    values, report = rundir.write(result, tmp_path / f"{name}-{n}")
    straight = result.positions[0] + 0.5 * (result.references[-1] - result.positions[0])  # all meet at 0
    assert np.linalg.norm(straight[0] - straight[1]) < 1e-9  # the problem really is a head-on conflict
    assert values["failed_local_solves"] == 0 and values["solver_failures"] == 0
    assert set(np.atleast_1d(planner.status)) == {"converged"}
    assert values["final_tracking_error_max_m"] < 0.05
    assert report.ok, report.worst().describe()  # continuous time, at d_safe, limits and workspace
    assert report.min_separation_m >= sc.d_safe
    assert result.infos[0].compute_time_s > 0 and all(i.compute_time_s < 0.05 for i in result.infos[1:])


def test_scp_converges_to_a_lower_energy_than_decoupled(crossing):
    """Centralized SCP optimizes all drones jointly; the decoupled one fixes drone 0 first."""
    sc = scenario.load(crossing)
    efforts = {}
    for name in ("scp", "dec-scp"):
        result = simulate(sc, make_planner(name), progress=False)
        efforts[name] = float((result.inputs**2).sum())
    assert efforts["scp"] <= efforts["dec-scp"] * (1 + 1e-3)


def test_non_converged_scp_is_a_counted_failed_solve(crossing):
    sc = scenario.load(crossing)
    planner = make_planner("scp", max_iterations=1)
    result = simulate(sc, planner, progress=False)
    assert result.infos[0].failed_solves == 1 and result.infos[0].solver_failures == sc.n_agents
    assert planner.status == "iteration limit"  # flew the last iterate: dynamically feasible, at the goal
    assert np.linalg.norm(result.positions[-1] - result.references[-1], axis=1).max() < 0.05


def test_bad_settings_and_models_are_input_errors(crossing, tmp_path):
    sc = scenario.load(crossing)
    with pytest.raises(InputError, match="qp_solver"):
        simulate(sc, make_planner("scp", qp_solver="gurobi"), progress=False)
    with pytest.raises(InputError, match="unknown key"):
        simulate(sc, make_planner("dec-scp", horizon_steps=3), progress=False)
    uni = scenario.load(write(tmp_path, TINY_UNICYCLE, "uni.toml"))
    with pytest.raises(InputError, match="double_integrator"):
        simulate(uni, make_planner("scp"), progress=False)


def test_osqp_and_piqp_converge_to_the_same_plan(crossing):
    sc = scenario.load(crossing)
    plans = [simulate(sc, make_planner("scp", qp_solver=s), progress=False).positions for s in ("piqp", "osqp")]
    assert np.abs(plans[0] - plans[1]).max() < 0.01
