"""Swarm density (workspace.density, sweep --density) and the per-trial assignment override."""

import csv
import math

import numpy as np
import pytest

from baselines.scp import SCPSettings, transition
from nbsdmpc import cli
from nbsdmpc.errors import InputError
from nbsdmpc.problem import reference, scenario
from nbsdmpc.problem.assignment import hungarian, swap
from nbsdmpc.studies.sweep import SweepConfig, read_rows, sweep
from tests.conftest import TINY_DI, write

STUDY = "reports/density_assignment/density_transition.toml"


def goals(sc) -> np.ndarray:
    """The goal each drone flies to: the reference's only (step) leg at arrival."""
    leg = reference.build(sc).legs[0]
    return leg.target.at(np.array([leg.arrive]))[0]


@pytest.mark.parametrize("density", [0.5, 2.0, 4.0])
def test_density_sizes_a_cube_of_n_over_density(density):
    sc = scenario.load(STUDY, density=density)
    side = sc.workspace_max - sc.workspace_min
    np.testing.assert_allclose(side, side[0])  # a cube
    assert math.isclose(float(np.prod(side)), 50 / density, rel_tol=1e-12)
    np.testing.assert_allclose((sc.workspace_max + sc.workspace_min) / 2, [0, 0, 2.5])  # the file's centre
    for points in (sc.starts, sc.show[0].slots):  # margin 0: starts and goals fill the whole cube
        assert np.all(points >= sc.workspace_min) and np.all(points <= sc.workspace_max)
        assert np.all(points.max(axis=0) - points.min(axis=0) > 0.8 * side)


def test_density_key_in_the_file_and_override_agree_and_ignore_scale(tmp_path):
    text = TINY_DI.replace("max = [2.0, 2.0, 3.0]", "max = [2.0, 2.0, 3.0]\ndensity = 0.2\nscale = \"cbrt\"")
    from_file = scenario.load(write(tmp_path, text), n_agents=6)
    from_override = scenario.load(write(tmp_path, TINY_DI, "plain.toml"), n_agents=6, density=0.2)
    for sc in (from_file, from_override):
        assert math.isclose(float(np.prod(sc.workspace_max - sc.workspace_min)), 30.0)  # 6 drones / 0.2 per m^3


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "dense", True])
def test_bad_density_is_one_line_input_error(tmp_path, bad):
    with pytest.raises(InputError) as err:
        scenario.load(write(tmp_path, TINY_DI), density=bad)
    assert "workspace.density" in str(err.value) and "\n" not in str(err.value)


def test_density_too_high_for_the_separation_names_it(tmp_path):
    with pytest.raises(InputError, match="separation: cannot place") as err:
        scenario.load(STUDY, density=40.0)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("args, fragment", [(["--density", "0"], "--density"), (["--density", "x"], "--density"),
                                            (["--assignment", "swapp"], 'did you mean "swap"')])
def test_cli_bad_density_or_assignment_exits_2(tmp_path, capsys, args, fragment):
    out = tmp_path / "never"
    assert cli.main(["sweep", str(write(tmp_path, TINY_DI)), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err and not out.exists()


def test_assignment_override_changes_the_goals_of_every_planner():
    by = {m: scenario.load(STUDY, density=4.0, assignment=m) for m in ("fixed", "swap", "hungarian")}
    starts, slots = by["fixed"].starts, by["fixed"].show[0].slots
    for sc in by.values():  # same seed: the same starts and the same goal set, only the permutation differs
        np.testing.assert_array_equal(sc.starts, starts)
        np.testing.assert_array_equal(sc.show[0].slots, slots)
    expected = {"fixed": slots, "swap": slots[swap(starts, slots)], "hungarian": slots[hungarian(starts, slots)]}
    squared = {}
    for method, sc in by.items():
        np.testing.assert_allclose(goals(sc), expected[method])  # the reference QP DMPC follows
        scp_goals = transition(sc, reference.build(sc), SCPSettings()).goals  # what SCP plans to
        np.testing.assert_allclose(scp_goals, expected[method])
        squared[method] = float(np.sum((expected[method] - starts) ** 2))
    assert squared["hungarian"] <= squared["swap"] < squared["fixed"]


def test_sweep_records_the_overrides_and_refuses_to_mix_them(tmp_path):
    tiny = write(tmp_path, TINY_DI)
    base = dict(planners=("scp",), agents=(3,), trials=1, executor="serial", out=tmp_path / "s", progress=False)
    sweep(SweepConfig(str(tiny), density=0.1, assignment="hungarian", **base))
    with open(tmp_path / "s" / "sweep.csv", newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["density"] == "0.1" and row["assignment"] == "hungarian" and row["success"] == "true"
    assert "density 0.1 drones/m³" in (tmp_path / "s" / "sweep.md").read_text()
    for other in (dict(density=0.2, assignment="hungarian"), dict(density=0.1, assignment="fixed"), {}):
        with pytest.raises(InputError, match="holds a sweep with density"):
            sweep(SweepConfig(str(tiny), **other, **base))


def test_a_sweep_csv_from_before_the_overrides_still_resumes(tmp_path):
    legacy = tmp_path / "sweep.csv"
    legacy.write_text(open("reports/sweep_scp_demo/sweep.csv").read())  # committed before --density existed
    rows = read_rows(legacy, "random_transition", "scp")
    assert rows and all(r["density"] == "" and r["assignment"] == "" for r in rows)
    with pytest.raises(InputError, match="holds a sweep with density"):
        read_rows(legacy, "random_transition", "scp", density=2.0)
