"""Scenario validation: every class of bad input is one clear line, exit 2 from the CLI, nothing written."""

import subprocess
import sys

import numpy as np
import pytest

from nbsdmpc.errors import InputError
from nbsdmpc.problem import scenario

from .conftest import TINY_DI, TINY_UNICYCLE, write


def load_text(tmp_path, text):
    return scenario.load(write(tmp_path, text))


def test_builtin_scenarios_load():
    names = scenario.builtin_names()
    assert {"star_to_spiral", "heart_to_ring", "antipodal_circle", "random_transition"} <= set(names)
    s = scenario.load("star_to_spiral")
    assert s.n_agents == 100 and s.model_name == "unicycle" and s.horizon == 20 and s.dt == 0.1
    assert s.d_safe == 5.0 and s.r == (0.1, 1.0) and s.limits["v_max"] == 10.0
    assert np.allclose(s.starts[:, 2], 100.0)


def test_random_transition_scales_workspace_with_cube_root():
    small = scenario.load("random_transition")
    big = scenario.load("random_transition", n_agents=400)
    ratio = (big.workspace_max - big.workspace_min) / (small.workspace_max - small.workspace_min)
    np.testing.assert_allclose(ratio, 2.0)  # (400 / 50)^(1/3)
    dist = np.linalg.norm(big.starts[:, None] - big.starts[None], axis=2) + np.eye(400) * 9
    assert dist.min() >= 0.75


def test_seed_fixes_random_patterns(tmp_path):
    a = load_text(tmp_path, TINY_DI)
    b = load_text(tmp_path, TINY_DI)
    c = scenario.load(write(tmp_path, TINY_DI), seed=99)
    np.testing.assert_array_equal(a.starts, b.starts)
    assert not np.allclose(a.starts, c.starts)


BAD = [
    # (replace this, with that, message fragments)
    ("horizon = 20", "horizon = 20\nhorizn = 3", ["horizn: unknown key", 'did you mean "horizon"']),
    ("dt = 0.1", 'dt = "fast"', ["dt: expected a number, got str"]),
    ("dt = 0.1", "dt = nan", ["dt: expected a finite number"]),
    ("dt = 0.1", "dt = -0.1", ["dt: expected a number > 0"]),
    ("horizon = 20", "horizon = 0", ["horizon: expected an integer >= 1"]),
    ("horizon = 20", "horizon = 2.5", ["horizon: expected an integer"]),
    ("v_max = 10.0", "v_max = inf", ["limits.v_max: expected a finite number"]),
    ("v_max = 10.0", "vmax = 10.0", ["limits.vmax: unknown key", 'did you mean "v_max"']),
    ('model = "unicycle"', 'model = "unicycel"', ['model: unknown value "unicycel"', 'did you mean "unicycle"']),
    ("d_safe = 5.0", "d_safe = 0.0", ["safety.d_safe: expected a number > 0"]),
    ("[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[-20.0, 0.0, 100.0], [-17.0, 0.0, 100.0]]",
     ["agents.start.positions", "d_safe"]),
    ("[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[-90.0, 0.0, 100.0], [20.0, 0.0, 100.0]]",
     ["agents.start", "outside the workspace"]),
    ("[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[20.0, 0.0, 100.0], [-70.0, 0.0, 100.0]]",
     ["show[0].formation", "slot 1", "outside the workspace"]),
    ("[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[20.0, 0.0, 100.0]]",
     ["show[0].formation.positions: expected 2 points, got 1"]),
    ("[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[20.0, 0.0, 120.0], [-20.0, 0.0, 100.0]]",
     ["show[0].formation", "fixed altitude"]),
    ('pattern = "points", positions = [[20.0', 'pattern = "pionts", positions = [[20.0',
     ['show[0].formation.pattern: unknown pattern "pionts"', 'did you mean "points"']),
    ("at = 6.0", "at = 60.0", ["show[0].at: expected a number >= 0 and <= 12"]),
    ('method = "fixed"', 'method = "hungarain"', ['assignment.method: unknown value "hungarain"',
                                                 'did you mean "hungarian"']),
    ("[planner.decentral]\nworkers = 1", "[planner.decentral]\nsigmma = 1.0", ["planner.decentral.sigmma",
                                                                               'did you mean "sigma"']),
    ("[planner.decentral]", "[[obstacles]]\ncenter = [-20.0, 0.0, 100.0]\nradius = 2.0\n[planner.decentral]",
     ["obstacles[0]", "starts inside the obstacle"]),
    ("name = \"tiny\"", "name = \"tiny\"\nfoo = [", ["not valid TOML"]),
    ("[planner.decentral]\nworkers = 1", "[planner.nsb]\nworkers = 1", ["planner.nsb: unknown key",
                                                                     'did you mean "nbs"']),
]


@pytest.mark.parametrize("old,new,fragments", BAD, ids=[b[1].splitlines()[-1][:30] for b in BAD])
def test_bad_input_is_one_clear_line(tmp_path, old, new, fragments):
    assert old in TINY_UNICYCLE
    path = write(tmp_path, TINY_UNICYCLE.replace(old, new, 1))
    with pytest.raises(InputError) as err:
        sc = scenario.load(path)
        from nbsdmpc.planners.base import make_planner  # planner tables are validated when the planner starts
        from nbsdmpc.problem.reference import build
        make_planner("decentral").reset(sc, build(sc), np.random.default_rng(0))
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(path))
    for fragment in fragments:
        assert fragment in message, message


def test_spin_faster_than_speed_limit(tmp_path):
    text = TINY_UNICYCLE.replace(
        'formation = { pattern = "points", positions = [[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]] }',
        'formation = { pattern = "circle", radius = 20.0, altitude = 100.0, spin = 1.0 }')
    with pytest.raises(InputError, match=r"show\[0\].formation.spin: the outermost slot would move at 20"):
        load_text(tmp_path, text)


def test_unknown_scenario_name_suggests_builtin():
    with pytest.raises(InputError, match='did you mean "star_to_spiral"'):
        scenario.load("star_to_spirl")


def test_cli_bad_input_exit_2_no_traceback_nothing_written(tmp_path):
    path = write(tmp_path, TINY_UNICYCLE.replace("dt = 0.1", "dt = -1.0"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "nbsdmpc.cli", "run", str(path), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "dt: expected a number > 0" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,fragment", [
    (["run", "antipodal_circle", "--agents", "0"], "--agents"),
    (["run", "antipodal_circle", "--planner", "nbz"], 'unknown planner "nbz"'),
    (["run", "no_such_scenario"], "not a scenario file nor a built-in scenario"),
    (["check", "/nonexistent/run"], "not a run directory"),
    (["frobnicate"], "invalid choice"),
])
def test_cli_bad_arguments(args, fragment, capsys):
    from nbsdmpc.cli import main
    assert main(args) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


def test_scenarios_command_lists_every_builtin(capsys):
    from nbsdmpc.cli import main
    from nbsdmpc.problem.scenario import builtin_names, load

    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == builtin_names()
    for line, name in zip(lines, builtin_names()):
        sc = load(name)
        assert line.split()[1] == sc.model_name and f"N={sc.n_agents}" in line


def test_scaled_table_grows_lengths_workspace_and_leg_times_not_holds():
    from nbsdmpc.problem.scenario import scaled_table

    raw = {"duration": 50.0, "agents": {"count": 10, "start": {"pattern": "circle", "radius": 20.0}},
           "workspace": {"min": [-50.0, -40.0, 0.0], "max": [50.0, 40.0, 100.0]},
           "show": [{"at": 10.0, "hold": 5.0, "formation": {"pattern": "line", "length": 30.0, "spin": 0.2}},
                    {"at": 30.0, "formation": {"pattern": "grid", "spacing": 6.0}}]}
    out = scaled_table(raw, 30)  # f = 3
    assert out["agents"]["start"]["radius"] == 60.0 and out["show"][0]["formation"]["length"] == 90.0
    assert out["show"][1]["formation"]["spacing"] == 18.0 and abs(out["show"][0]["formation"]["spin"] - 0.2 / 3) < 1e-15
    assert out["workspace"]["min"] == [-150.0, -120.0, 0.0] and out["workspace"]["max"] == [150.0, 120.0, 100.0]
    assert [k["at"] for k in out["show"]] == [30.0, 30.0 + 5.0 + 45.0]  # legs 10 s and 15 s x 3, the hold kept
    assert out["duration"] == 80.0 + 20.0  # the tail after the last arrival kept
    assert raw["agents"]["start"]["radius"] == 20.0  # the input is not changed


def test_start_jitter_is_drawn_from_the_seed_and_keeps_starts_apart(tmp_path):
    """agents.start.jitter moves each start by at most that many metres (a horizontal disc for the
    unicycle), the same for the same seed, differently for another; the slots of the show are unchanged."""
    text = TINY_UNICYCLE.replace("[20.0, 0.0, 100.0]] }", "[20.0, 0.0, 100.0]], jitter = 1.5 }")
    assert text != TINY_UNICYCLE
    plain = scenario.load(write(tmp_path, TINY_UNICYCLE))
    a, b = (scenario.load(write(tmp_path, text)) for _ in range(2))
    other = scenario.load(write(tmp_path, text), seed=plain.seed + 1)
    assert np.array_equal(a.starts, b.starts) and not np.allclose(a.starts, other.starts)
    moved = np.linalg.norm(a.starts - plain.starts, axis=1)
    assert np.all(moved <= 1.5 + 1e-12) and moved.max() > 0.1
    assert np.allclose(a.starts[:, 2], plain.starts[:, 2])  # planar: in the horizontal plane
    gaps = np.linalg.norm(a.starts[:, None] - a.starts[None], axis=2) + np.eye(len(a.starts)) * 1e9
    assert gaps.min() >= a.d_safe
    assert all(np.array_equal(f.slots, g.slots) for f, g in zip(a.show, plain.show))
    with pytest.raises(InputError, match="agents.start.jitter: expected"):
        scenario.load(write(tmp_path, text.replace("jitter = 1.5", "jitter = -1")))


def test_a_scaled_show_keeps_its_settling_time_after_the_grown_legs_arrive():
    """crossing_flows' leg arrives at 28.1 s, not at its keyframe's 20 s (the reference's speed), so the
    file leaves 11.9 s after it; grown to N = 50 the leg arrives at 70.3 s and the run still leaves that."""
    from nbsdmpc.problem.reference import build

    file = scenario.load("crossing_flows")
    tail = file.duration - build(file).final_arrival
    grown = scenario.load("crossing_flows", n_agents=50, scaled=True)
    arrival = build(grown).final_arrival
    assert arrival > 2 * build(file).final_arrival
    assert arrival + tail <= grown.duration < arrival + tail + grown.dt + 1e-9
    assert round(grown.duration / grown.dt, 6).is_integer()


def test_reports_name_a_builtin_by_its_repository_path_not_this_machines(tmp_path):
    """Committed reports print a scenario's source: a built-in as scenarios/<name>.toml, a user file as given."""
    assert scenario.shown(scenario.load("antipodal_circle").source) == "scenarios/antipodal_circle.toml"
    assert scenario.shown(scenario.load("antipodal_circle", n_agents=30, scaled=True).source).startswith(
        "scenarios/antipodal_circle.toml (scaled")
    own = str(tmp_path / "mine.toml")
    assert scenario.shown(own) == own
