"""Bad input everywhere: a corpus of malformed scenario files, a property test of the loader, bad CLI
arguments and bad env constructor arguments. Each must give one clear line (exit 2), no traceback,
nothing written."""

import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.problem import reference, scenario
from nbsdmpc.sim.env import FormationEnv

CORPUS = sorted((Path(__file__).parent / "data" / "bad_scenarios").glob("*.toml"))


def expected(path: Path) -> str:
    """The message fragment a corpus file names on its first line, `# expect: ...`."""
    first = path.read_bytes().split(b"\n", 1)[0].decode("utf-8", "replace")
    assert first.startswith("# expect: "), path
    return first.removeprefix("# expect: ")


def test_corpus_is_large_and_varied():
    assert len(CORPUS) >= 30
    kinds = {p.stem.split("_")[0] for p in CORPUS}
    assert {"syntax", "type", "missing", "unknown", "nan", "inf", "zero", "negative", "absurd"} <= kinds


@pytest.mark.parametrize("path", CORPUS, ids=[p.stem for p in CORPUS])
def test_bad_scenario_file_exit_2_one_line_nothing_written(path, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--workers", "1", "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"nbsdmpc: error: {path}"), err
    assert expected(path) in err, err
    assert not out.exists()


@pytest.mark.parametrize("name", ["syntax_unclosed_bracket", "hold_longer_than_duration", "negative_planner_sigma"])
def test_bad_scenario_through_python_m_nbsdmpc(name, tmp_path):
    path = next(p for p in CORPUS if p.stem == name)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "nbsdmpc", "run", str(path), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert expected(path) in proc.stderr
    assert not out.exists()


# ---------------------------------------------------------------- property test of the loader

@st.composite
def valid_scenarios(draw) -> dict:
    """A random scenario table the loader accepts: model, timing, a few drones, one or two keyframes."""
    model = draw(st.sampled_from(["unicycle", "double_integrator"]))
    n = draw(st.integers(1, 6))
    dt = draw(st.sampled_from([0.1, 0.2]))
    half = draw(st.floats(20.0, 80.0))
    spacing = draw(st.floats(6.0, 10.0))
    altitude = 50.0
    v_max = draw(st.floats(2.0, 10.0))
    raw = {
        "name": "prop", "model": model, "dt": dt, "horizon": draw(st.integers(1, 15)),
        "duration": draw(st.floats(60.0, 200.0)), "seed": draw(st.integers(0, 2**32 - 1)),
        "goal_tolerance": 0.5,
        "limits": {"v_max": v_max},
        "safety": {"d_safe": draw(st.floats(1.0, 5.0)), "downwash": draw(st.floats(1.0, 2.0))},
        "workspace": {"min": [-half, -half, 0.0], "max": [half, half, 100.0]},
        "agents": {"count": n, "start": {"pattern": "grid", "spacing": spacing, "altitude": altitude,
                                         "center": [0.0, 0.0]}},
        "show": [{"at": draw(st.floats(0.0, 20.0)),
                  "formation": {"pattern": draw(st.sampled_from(["circle", "line", "ring"])),
                                "radius": 15.0, "altitude": altitude}}],
        "assignment": {"method": draw(st.sampled_from(["hungarian", "swap", "fixed"]))},
    }
    shape = raw["show"][0]["formation"]
    if shape["pattern"] == "line":
        shape.pop("radius")
        shape["length"] = 30.0
    if draw(st.booleans()):
        raw["obstacles"] = [{"shape": draw(st.sampled_from(["sphere", "cylinder"])),
                             "center": [0.0, half - 3.0, altitude], "radius": 1.0}]
    if draw(st.booleans()):
        raw["wind"] = {"speed": [draw(st.floats(0.0, 0.5 * v_max)), 0.0, 0.0], "gust": draw(st.floats(0.0, 1.0)),
                       "max": 0.9 * v_max}
    return raw


def _paths(table, prefix=()):
    """Every (path, value) inside a nested table, lists included."""
    items = table.items() if isinstance(table, dict) else enumerate(table)
    for key, value in items:
        yield prefix + (key,), value
        if isinstance(value, (dict, list)):
            yield from _paths(value, prefix + (key,))


JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.integers(-5, 5), max_size=4), st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@st.composite
def perturbed(draw) -> dict:
    """A valid scenario with one to three random changes: a value replaced by junk, a key deleted or added."""
    raw = draw(valid_scenarios())
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p, _ in _paths(raw)]
        path = draw(st.sampled_from(paths))
        parent = raw
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if action == "replace":
            parent[path[-1]] = draw(JUNK)
        elif action == "delete" and isinstance(parent, dict):
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(JUNK)
    return raw


def load_cleanly(raw: dict) -> bool:
    """True when accepted (and the show can be timed), False on InputError; anything else propagates."""
    try:
        sc = scenario.from_dict(copy.deepcopy(raw), source="prop.toml")
        reference.build(sc)  # the show can be timed and assigned
    except InputError as exc:
        message = str(exc)
        assert message.startswith("prop.toml: ") and "\n" not in message, message
        return False
    assert np.all(np.isfinite(sc.starts)) and sc.dt > 0 and sc.horizon >= 1
    return True


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_scenarios())
def test_loader_accepts_valid_scenarios(raw):
    assert load_cleanly(raw)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(perturbed())
def test_loader_accepts_or_rejects_perturbed_scenarios_cleanly(raw):
    load_cleanly(raw)


# ---------------------------------------------------------------- CLI and env arguments

@pytest.mark.parametrize("args,fragment", [
    (["run", "antipodal_circle", "--seed", "-1"], "--seed"),
    (["run", "antipodal_circle", "--seed", "abc"], "--seed"),
    (["run", "antipodal_circle", "--steps", "0"], "--steps"),
    (["run", "antipodal_circle", "--workers", "-2"], "--workers"),
    (["run", "antipodal_circle", "--agents", "1e3"], "--agents"),
    (["run"], "scenario"),
    (["run", "antipodal_circle", "--frobnicate"], "unrecognized arguments"),
    (["compare", "antipodal_circle", "--planners", "nbs,nbs"], "--planners: expected distinct"),
    (["compare", "antipodal_circle", "--planners", "nbs,centrl"], 'did you mean "central"'),
    (["run", "wind_gust"], 'did you mean "wind_gusts"'),
])
def test_cli_bad_arguments_one_line(args, fragment, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1, err


def test_cli_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("x")
    assert main(["run", "antipodal_circle", "--agents", "2", "--out", str(target)]) == 2
    assert "--out" in capsys.readouterr().err and target.read_text() == "x"


def test_cli_check_of_a_corrupt_run_directory(tmp_path, capsys):
    (tmp_path / "run.json").write_text("{not json")
    (tmp_path / "trajectory.csv").write_text("t,agent\n")
    assert main(["check", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "run.json" in err and "not valid JSON" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("kwargs,fragment", [
    ({"seed": -1}, "seed"), ({"seed": 2**40}, "seed"), ({"seed": "x"}, "seed"),
    ({"collision_penalty": math.nan}, "collision_penalty"), ({"collision_penalty": -1.0}, "collision_penalty"),
    ({"k_obstacles": -1}, "k_obstacles"), ({"terminate_on_collision": "yes"}, "terminate_on_collision"),
    ({"terminate_on_exit": 1}, "terminate_on_exit"), ({"scenario": 42}, "scenario"),
    ({"scenario": "tests/data/bad_scenarios/nan_dt.toml"}, "dt: expected a finite number"),
])
def test_env_bad_constructor_arguments(kwargs, fragment):
    with pytest.raises(InputError, match=fragment) as err:
        FormationEnv(**kwargs)
    assert "\n" not in str(err.value)
