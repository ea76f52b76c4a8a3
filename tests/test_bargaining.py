"""NBS-DMPC: bargaining log contract, safeguards, modes, serial = parallel, bad settings."""

import csv

import numpy as np
import pytest

from nbsdmpc import scenario
from nbsdmpc.bargaining import COLUMNS
from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.planning import make_planner
from nbsdmpc.reference import build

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


@pytest.mark.parametrize("mode", ["jacobi", "gauss-seidel"])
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


def test_nbs_serial_equals_processes(tmp_path):
    path = write(tmp_path, TINY_DI.replace("[planner.decentral]", "[planner.nbs]\n[planner.decentral]"))
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        main(["run", str(path), "--planner", "nbs", "--out", str(out), "--workers", workers, "--steps", "15"])
        outs.append(out)
    assert (outs[0] / "trajectory.csv").read_text() == (outs[1] / "trajectory.csv").read_text()
    a, b = (read_log(o / "bargaining.csv") for o in outs)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("line,fragment", [
    ('mode = "jacoby"', 'planner.nbs.mode: unknown value "jacoby"'),
    ("max_iterations = 2.5", "planner.nbs.max_iterations: expected an integer"),
    ("tolerance = -1.0", "tolerance"),
    ("max_iteratons = 3", 'did you mean "max_iterations"'),
])
def test_nbs_bad_settings(tmp_path, line, fragment):
    sc = scenario.load(write(tmp_path, TINY_UNICYCLE + f"\n[planner.nbs]\n{line}\n"))
    with pytest.raises(InputError, match=fragment):
        make_planner("nbs").reset(sc, build(sc), np.random.default_rng(0))
