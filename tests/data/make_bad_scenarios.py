"""Regenerate tests/data/bad_scenarios/ (run from the repo root: python tests/data/make_bad_scenarios.py tests/data/bad_scenarios).

Each case is (file name, the message fragment the loader must print, the TOML text); the fragment is the
file's first line, `# expect: ...`, read by tests/test_bad_input.py."""
import sys
from pathlib import Path
sys.path.insert(0, ".")
from tests.conftest import TINY_UNICYCLE as U, TINY_DI as D

def sub(base, old, new):
    assert old in base, old
    return base.replace(old, new, 1)

def drop_line(base, line):
    assert line + "\n" in base, line
    return base.replace(line + "\n", "", 1)

def drop_table(base, header):
    lines = base.splitlines(True)
    out, skip = [], False
    for ln in lines:
        if ln.strip().startswith("["):
            skip = ln.strip() == header
        if not skip:
            out.append(ln)
    return "".join(out)

PTS = "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]"
TGT = "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]"
CASES = [
 ("syntax_unclosed_bracket", "not valid TOML", sub(U, "dt = 0.1", "dt = [0.1")),
 ("syntax_duplicate_key", "not valid TOML", sub(U, "dt = 0.1", "dt = 0.1\ndt = 0.2")),
 ("syntax_garbage_line", "not valid TOML", sub(U, "seed = 3", "seed = 3\nthis is not toml")),
 ("empty_file", "model: missing", ""),
 ("type_dt_string", "dt: expected a number, got str", sub(U, "dt = 0.1", 'dt = "fast"')),
 ("type_horizon_float", "horizon: expected an integer", sub(U, "horizon = 20", "horizon = 2.5")),
 ("type_count_bool", "agents.count: expected an integer", sub(U, "count = 2", "count = true")),
 ("type_limits_not_table", "limits: expected a table", sub(drop_table(U, "[limits]"), "[safety]", "limits = 3\n[safety]")),
 ("type_workspace_min_string", "workspace.min: expected a list of 3 numbers", sub(U, "min = [-60.0, -60.0, 0.0]", 'min = "low"')),
 ("type_workspace_min_short", "workspace.min: expected a list of 3 numbers", sub(U, "min = [-60.0, -60.0, 0.0]", "min = [-60.0, -60.0]")),
 ("type_show_not_tables", "show: expected one or more [[show]] keyframes", U.split("[[show]]")[0].replace("seed = 3", "seed = 3\nshow = 3") + '[assignment]\nmethod = "fixed"\n'),
 ("type_radius_string", "show[0].formation.radius", sub(U, f'formation = {{ pattern = "points", positions = {TGT} }}', 'formation = { pattern = "circle", radius = "big", altitude = 100.0 }')),
 ("type_planner_not_table", "planner.decentral: expected a table", sub(U, "[planner.decentral]\nworkers = 1\n", "") .replace('seed = 3', 'seed = 3\nplanner = { decentral = 5 }')),
 ("missing_model", "model: missing", drop_line(U, 'model = "unicycle"')),
 ("missing_dt", "dt: missing", drop_line(U, "dt = 0.1")),
 ("missing_safety", "safety: missing", drop_table(U, "[safety]")),
 ("missing_agents", "agents: missing", drop_table(U, "[agents]")),
 ("missing_workspace", "workspace: missing", drop_table(U, "[workspace]")),
 ("missing_show", "show: expected one or more", drop_table(U, "[[show]]")),
 ("missing_start_pattern", "agents.start.pattern: missing", sub(U, 'start = { pattern = "points", ', "start = { ")),
 ("unknown_top_key", 'horizn: unknown key', sub(U, "horizon = 20", "horizon = 20\nhorizn = 3")),
 ("unknown_limits_key", 'limits.vmax: unknown key', sub(U, "v_max = 10.0", "vmax = 10.0")),
 ("unknown_safety_key", 'safety.dsafe: unknown key', sub(U, "d_safe = 5.0", "dsafe = 5.0")),
 ("unknown_pattern", 'show[0].formation.pattern: unknown pattern "pionts"', sub(U, f'pattern = "points", positions = {TGT}', f'pattern = "pionts", positions = {TGT}')),
 ("unknown_planner", "planner.nsb: unknown key", sub(U, "[planner.decentral]", "[planner.nsb]")),
 ("unknown_model", 'model: unknown value "unicycel"', sub(U, 'model = "unicycle"', 'model = "unicycel"')),
 ("unknown_profile", 'show[0].profile: unknown value "wiggly"', sub(U, "at = 6.0", 'at = 6.0\nprofile = "wiggly"')),
 ("unknown_obstacle_shape", 'obstacles[0].shape: unknown value "cube"', sub(U, "[planner.decentral]", '[[obstacles]]\nshape = "cube"\ncenter = [0.0, 30.0, 100.0]\nradius = 2.0\n[planner.decentral]')),
 ("nan_dt", "dt: expected a finite number", sub(U, "dt = 0.1", "dt = nan")),
 ("inf_v_max", "limits.v_max: expected a finite number", sub(U, "v_max = 10.0", "v_max = inf")),
 ("nan_start_position", "agents.start.positions", sub(U, PTS, "[[-20.0, nan, 100.0], [20.0, 0.0, 100.0]]")),
 ("inf_workspace", "workspace.max: expected finite numbers", sub(U, "max = [60.0, 60.0, 200.0]", "max = [inf, 60.0, 200.0]")),
 ("negative_dt", "dt: expected a number > 0", sub(U, "dt = 0.1", "dt = -0.1")),
 ("zero_dt", "dt: expected a number > 0", sub(U, "dt = 0.1", "dt = 0.0")),
 ("zero_v_max", "limits.v_max: expected a number > 0", sub(U, "v_max = 10.0", "v_max = 0.0")),
 ("negative_omega_max", "limits.omega_max: expected a number > 0", sub(U, "omega_max = 1.0", "omega_max = -1.0")),
 ("zero_a_max", "limits.a_max: expected a number > 0", sub(D, "a_max = 1.0", "a_max = 0.0")),
 ("zero_d_safe", "safety.d_safe: expected a number > 0", sub(U, "d_safe = 5.0", "d_safe = 0.0")),
 ("zero_downwash", "safety.downwash: expected a number > 0", sub(U, "d_safe = 5.0", "d_safe = 5.0\ndownwash = 0.0")),
 ("zero_horizon", "horizon: expected an integer >= 1", sub(U, "horizon = 20", "horizon = 0")),
 ("zero_agents", "agents.count: expected an integer >= 1", sub(U, "count = 2", "count = 0")),
 ("negative_seed", "seed: expected an integer >= 0", sub(U, "seed = 3", "seed = -1")),
 ("zero_obstacle_radius", "obstacles[0].radius: expected a number > 0", sub(U, "[planner.decentral]", '[[obstacles]]\ncenter = [0.0, 30.0, 100.0]\nradius = 0.0\n[planner.decentral]')),
 ("zero_mass", "energy.mass: expected a number > 0", sub(U, "[planner.decentral]", "[energy]\nmass = 0.0\n[planner.decentral]")),
 ("negative_goal_tolerance", "goal_tolerance: expected a number > 0", sub(U, "goal_tolerance = 1.0", "goal_tolerance = -1.0")),
 ("negative_planner_sigma", "planner.nbs.sigma: expected a number > 0", U + "\n[planner.nbs]\nsigma = -0.01\n"),
 ("unknown_planner_solver", 'planner.nbs.solver: unknown value "fast"', U + '\n[planner.nbs]\nsolver = "fast"\n'),
 ("overlapping_starts", "agents.start.positions: the 2 slots", sub(U, PTS, "[[-20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]")),
 ("close_starts", "agents.start.positions: the 2 slots of \"points\" lie 3 m apart", sub(U, PTS, "[[-20.0, 0.0, 100.0], [-17.0, 0.0, 100.0]]")),
 ("start_outside_workspace", "outside the workspace", sub(U, PTS, "[[-90.0, 0.0, 100.0], [20.0, 0.0, 100.0]]")),
 ("target_outside_workspace", "show[0].formation: slot 1", sub(U, TGT, "[[20.0, 0.0, 100.0], [-70.0, 0.0, 100.0]]")),
 ("target_below_ground", "show[0].formation", sub(D, '[[show]]\nat = 0.0\nformation = { pattern = "random", separation = 0.75 }', '[[show]]\nat = 0.0\nformation = { pattern = "points", positions = [[0,0,-1],[1,0,1],[0,1,1],[1,1,1]] }')),
 ("target_altitude_change_unicycle", "fixed altitude", sub(U, TGT, "[[20.0, 0.0, 120.0], [-20.0, 0.0, 100.0]]")),
 ("workspace_inverted", "workspace.max: expected max > min", sub(U, "min = [-60.0, -60.0, 0.0]", "min = [-60.0, 80.0, 0.0]")),
 ("start_inside_obstacle", "obstacles[0]", sub(U, "[planner.decentral]", "[[obstacles]]\ncenter = [-20.0, 0.0, 100.0]\nradius = 2.0\n[planner.decentral]")),
 ("keyframe_after_duration", "show[0].at: expected a number >= 0 and <= 12", sub(U, "at = 6.0", "at = 60.0")),
 ("keyframes_not_increasing", "show[1].at: expected keyframe times to increase", U + f'\n[[show]]\nat = 5.0\nformation = {{ pattern = "points", positions = {PTS} }}\n'),
 ("duration_shorter_than_dt", "duration: expected a number >= 0.1", sub(U, "duration = 12.0", "duration = 0.05")),
 ("hold_longer_than_duration", "show[0].hold: expected a number >= 0 and <= 12", sub(U, "at = 6.0", "at = 6.0\nhold = 20.0")),
 ("spin_too_fast", "show[0].formation.spin", sub(U, f'formation = {{ pattern = "points", positions = {TGT} }}', 'formation = { pattern = "circle", radius = 20.0, altitude = 100.0, spin = 1.0 }')),
 ("absurd_agent_count", "agents.count: expected an integer >= 1 and <= 100000", sub(U, "count = 2", "count = 1000000000")),
 ("absurd_horizon", "horizon: expected an integer >= 1 and <= 500", sub(U, "horizon = 20", "horizon = 9000")),
 ("absurd_steps", "duration: 900000 s at dt 0.001 s", sub(sub(U, "duration = 12.0", "duration = 900000.0"), "dt = 0.1", "dt = 0.001")),
 ("absurd_dt", "dt: expected a number > 0 and <= 60", sub(U, "dt = 0.1", "dt = 1000.0")),
 ("absurd_seed", "seed: expected an integer >= 0 and <= 4294967295", sub(U, "seed = 3", "seed = 99999999999999")),
 ("wrong_cost_r_length", "cost.r: expected a list of 2 numbers", sub(U, "[planner.decentral]", "[cost]\nr = [1.0, 1.0, 1.0]\n[planner.decentral]")),
 ("too_few_points", "show[0].formation.positions: expected 2 points, got 1", sub(U, TGT, "[[20.0, 0.0, 100.0]]")),
 ("unknown_assignment", 'assignment.method: unknown value "hungarain"', sub(U, 'method = "fixed"', 'method = "hungarain"')),
 ("random_too_dense", "separation", sub(D, "count = 4", "count = 300")),
 ("not_utf8", "cannot read", None),
 ("wind_faster_than_drones", "wind.max: expected less than limits.v_max 10", U + "\n[wind]\nspeed = [3.0, 0.0, 0.0]\nmax = 12.0\n"),
 ("wind_vertical_unicycle", "wind.speed: the unicycle flies at a fixed altitude", U + "\n[wind]\nspeed = [3.0, 0.0, 1.0]\n"),
 ("negative_wind_gust", "wind.gust: expected a number >= 0", U + "\n[wind]\ngust = -1.0\n"),
 ("unknown_wind_key", "wind.gusts: unknown key", U + "\n[wind]\ngusts = 1.0\n"),
]

out = Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True)
for name, expect, text in CASES:
    p = out / f"{name}.toml"
    if text is None:
        p.write_bytes(b"# expect: " + expect.encode() + b"\nname = \"\xff\xfe\"\n")
        continue
    p.write_text(f"# expect: {expect}\n" + text)
print(len(CASES))
