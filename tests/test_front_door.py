"""The Python front door (nbsdmpc.load_scenario, simulate, compare; Result.metrics and write) and the
example that tours it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import nbsdmpc
from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.planners.base import make_planner

from .conftest import TINY_UNICYCLE, write

ROOT = Path(__file__).resolve().parents[1]


def test_metrics_in_memory_are_those_of_the_written_run_and_its_check(tmp_path):
    result = nbsdmpc.simulate(nbsdmpc.load_scenario("antipodal_circle", n_agents=4), planner="decentral", steps=30)
    in_memory = json.loads(json.dumps(result.metrics, default=float))
    written = result.write(tmp_path / "run")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text()) == in_memory
    assert json.loads(json.dumps(written, default=float)) == in_memory
    assert result.safety.to_dict() == json.loads((tmp_path / "run" / "safety.json").read_text())
    assert in_memory["steps"] == 30 and in_memory["collision_pairs"] == 0
    assert main(["check", str(tmp_path / "run")]) == 0


def test_a_collision_shows_in_memory_as_on_disk(tmp_path):
    """The penalty-only decentralized planner with the penalty switched off (sigma huge) flies head-on
    through its neighbour: the in-memory checker sees the collision that `nbsdmpc check` reports."""
    path = write(tmp_path, TINY_UNICYCLE)
    result = nbsdmpc.simulate(path, planner="decentral", collision="penalty", sigma=1e12, workers=1)
    result.write(tmp_path / "run")
    assert result.metrics["collision_pairs"] > 0 and not result.metrics["success"]
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["collision_pairs"] == result.metrics["collision_pairs"]
    assert main(["check", str(tmp_path / "run")]) == 1


def test_settings_go_to_a_planner_by_name_only():
    sc = nbsdmpc.load_scenario("antipodal_circle", n_agents=2)
    with pytest.raises(TypeError, match="settings apply to a planner given by name"):
        nbsdmpc.simulate(sc, planner=make_planner("decentral"), steps=1, workers=1)
    with pytest.raises(InputError, match="unknown planner"):
        nbsdmpc.simulate(sc, planner="nbss", steps=1)


def test_compare_from_python_writes_the_report(tmp_path):
    short = TINY_UNICYCLE.replace("duration = 12.0", "duration = 3.0").replace("at = 6.0", "at = 2.0")
    rows = nbsdmpc.compare(write(tmp_path, short), planners=("decentral",), out=tmp_path / "report", workers=1)
    assert list(rows) == ["decentral"] and "min_separation_m" in rows["decentral"]
    assert (tmp_path / "report" / "report.md").is_file()


def test_import_is_light_and_the_example_runs(tmp_path):
    code = "import sys, nbsdmpc; print(nbsdmpc.__version__, 'casadi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [nbsdmpc.__version__, "False"]
    run = tmp_path / "run"
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "run_planner.py"), str(run)], capture_output=True,
                          text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "min separation" in done.stdout
    assert main(["check", str(run)]) == 0
