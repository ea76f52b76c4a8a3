"""The convergence study end to end on a tiny scenario, and the centralized NBS solver on 3 drones."""

import csv
from dataclasses import replace

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.planners import nash
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate
from nbsdmpc.studies import convergence
from nbsdmpc.studies.convergence import RecordingNBS, pick_sensitivity_agents, records

from .conftest import TINY_UNICYCLE, write

THREE = TINY_UNICYCLE.replace("count = 2", "count = 3").replace(
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]",
    "[[-20.0, 0.0, 100.0], [10.0, 17.32, 100.0], [10.0, -17.32, 100.0]]").replace(
    "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]",
    "[[20.0, 0.0, 100.0], [-10.0, -17.32, 100.0], [-10.0, 17.32, 100.0]]") + "\n[planner.nbs]\nworkers = 1\n"


LANES = TINY_UNICYCLE.replace(
    "[[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]]", "[[-20.0, -15.0, 100.0], [-20.0, 15.0, 100.0]]").replace(
    "[[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]]", "[[20.0, -15.0, 100.0], [20.0, 15.0, 100.0]]") + \
    "\n[planner.nbs]\nworkers = 1\n"  # two drones on parallel lanes 30 m apart: they never interact


def read(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_study_end_to_end_on_tiny_scenario(tmp_path):
    path = write(tmp_path, TINY_UNICYCLE + "\n[planner.nbs]\nworkers = 1\n")
    out = tmp_path / "study"
    code = main(["convergence", str(path), "--steps", "40", "--sigma", "0.01,0.03", "--tolerance", "1e-3",
                 "--max-iterations", "10", "--mode", "jacobi,gauss-seidel", "--samples", "2", "--optimality-samples", "3",
                 "--out", str(out), "--workers", "2"])
    assert code == 0
    text = (out / "convergence.md").read_text()
    for heading in ("Iterations to converge", "monotonically non-increasing", "individual rationality",
                    "centralized NBS", "Sensitivity", "The bargaining against the centralized NBS"):
        assert heading in text
    for figure in ("iterations_histogram", "iterations_vs_n", "g_vs_iteration", "nash_vs_iteration", "sigma",
                   "sensitivity"):
        assert (out / f"{figure}.png").stat().st_size > 1000
    summary = read(out / "summary.csv")
    # both rules at the scaling N, then sigma 0.03, gauss-seidel and the seed rule with a fixed sigma
    assert [(r["group"], r["bargaining"]) for r in summary] == [
        ("scaling", "nash"), ("scaling", "seed"), ("sigma", "nash"), ("mode", "nash"), ("sigma_update", "seed")]
    assert summary[4]["sigma_update"] == "fixed"
    for row in summary[:2]:  # the scaling runs are compared with the centralized NBS
        assert int(row["nbs_steps_compared"]) >= 1 and row["nbs_gap_median"] != "nan"
    assert float(summary[0]["sigma_floor_share"]) == 0.0  # the nash rule keeps the game's sigma
    steps = read(out / "steps.csv")
    assert len(steps) == 5 * 40
    base = [r for r in steps if r["config"] == summary[0]["label"]]
    conflict = [r for r in base if r["conflict"] == "True"]
    assert conflict and max(int(r["iterations"]) for r in conflict) >= 2  # the swap made them bargain
    # G rises are counted exactly where the logged G rises
    log = np.loadtxt(out / "runs" / summary[0]["label"] / "bargaining.csv", delimiter=",", skiprows=1)
    for r in conflict:
        rows = log[(log[:, 0] == int(r["step"])) & (log[:, 2] == 0)]
        g = rows[np.argsort(rows[:, 1]), 9]
        assert (r["monotone"] == "True") == bool(np.all(np.diff(g) <= 1e-9 * np.maximum(1, np.abs(g[:-1]))))
    optimality = read(out / "optimality.csv")
    assert optimality and all(float(o["central_nbs_max_excess"]) <= 1e-4 for o in optimality)
    assert "Not measured" not in text


def test_central_nbs_is_individually_rational_on_three_drones(tmp_path):
    sc = scenario.load(write(tmp_path, THREE))
    planner = RecordingNBS(True, workers=1)
    recorded = records(simulate(sc, planner, n_steps=40, progress=False))
    assert recorded, "the three drones never came into conflict"
    rec = recorded[len(recorded) // 2]
    model, sigma_inv = sc.make_model(), 1 / planner.settings.sigma
    costs = nash.JointCosts(model, rec.shape, rec.problems, rec.profiles.neighbors)
    dis = rec.profiles.disagreement
    Jd, Pd = costs(np.array([s.states for s in dis]), np.array([s.inputs for s in dis]))
    d = Jd + sigma_inv * Pd
    B = nash.players(Pd)
    assert len(B) >= 2
    final = rec.profiles.final
    result = nash.solve(costs, d, sigma_inv, B, np.array([s.states for s in final]),
                        np.array([s.inputs for s in final]))
    assert result.success, result.status
    assert np.all(result.Jhat <= d + 1e-6 * np.maximum(1, np.abs(d)))
    assert np.all(d[B] - result.Jhat[B] > 0) and np.isfinite(result.log_product)
    # the plans satisfy the dynamics: re-simulated inputs reproduce the states
    for x, u in zip(result.states, result.inputs):
        xs = [x[0]]
        for ui in u:
            xs.append(model.step(xs[-1][None], ui[None])[0])
        assert np.allclose(np.vstack(xs), x, atol=1e-6)
    # and it is at least as good a bargain as the distributed outcome, evaluated the same way
    Jf, Pf = costs(np.array([s.states for s in final]), np.array([s.inputs for s in final]))
    assert result.log_product >= nash.log_product(d, Jf + sigma_inv * Pf, B) - 1e-6


def test_bad_options_exit_2_and_write_nothing(tmp_path, capsys):
    path = write(tmp_path, TINY_UNICYCLE)
    out = tmp_path / "study"
    for bad in (["--mode", "jacobi,newton"], ["--sigma", "0.01,-1"], ["--agents", "3,3"], ["--checkpoint-every", "-5"]):
        assert main(["convergence", str(path), "--out", str(out), *bad]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not out.exists()


def test_sensitivity_agents_default_is_smallest_n_with_a_conflict():
    rows = [{"n_agents": 50, "conflict_steps": 0, "steps": 300}, {"n_agents": 100, "conflict_steps": 101, "steps": 300},
            {"n_agents": 10, "conflict_steps": 0, "steps": 300}, {"n_agents": 200, "conflict_steps": 250, "steps": 300}]
    n, why = pick_sensitivity_agents(rows)
    assert n == 100 and "conflict step (101 of 300)" in why
    n, why = pick_sensitivity_agents([{**r, "conflict_steps": 0} for r in rows])
    assert n == 10 and "no scaling run had a conflict step" in why


def test_study_without_sensitivity_agents_runs_it_after_the_scaling_runs(tmp_path):
    path = write(tmp_path, LANES)
    study = convergence.Study(scenario=str(path), agents=(2,), sigmas=(0.01, 0.03), tolerances=(1e-3,),
                              max_iterations=(10,), modes=("jacobi",), steps=20, sensitivity_agents=None,
                              samples=2, optimality_samples=2, workers=2, rules=("nash",))
    out = tmp_path / "study"
    convergence.run(study, out, progress=False)
    summary = read(out / "summary.csv")
    assert [(r["group"], r["n_agents"], r["sigma"]) for r in summary] == [("scaling", "2", "0.01"),
                                                                         ("sigma", "2", "0.03"),
                                                                         ("sigma_update", "2", "0.01")]
    assert all(r["conflict_steps"] == "0" for r in summary)
    text = (out / "convergence.md").read_text()
    assert "Sensitivity runs at N = 2: no scaling run had a conflict step, so the smallest N" in text
    assert "Not measured here. The centralized NBS" in text and "reports/convergence_antipodal_circle/" in text


def test_iterations_per_step_are_counted_from_the_log():
    """step_rows against a hand-made log: a step logged at iterations 0..3 bargained 3 times, one logged
    at 0..1 once, and G's rises are counted where G went up."""
    from types import SimpleNamespace

    from nbsdmpc.io.bargaining_log import COLUMNS
    from nbsdmpc.studies.convergence import step_rows

    rows = []
    for k, G in ((0, [10.0, 8.0, 9.0, 7.0]), (1, [5.0, 5.0])):
        for p, g in enumerate(G):
            for agent in range(2):
                values = {"step": k, "iteration": p, "agent": agent, "J": g / 2, "Jhat": g / 2, "P": 1.0, "sigma": 0.01,
                          "d": G[0] / 2, "gain": (G[0] - g) / 2, "G": g, "nash_log_product": 0.0}
                rows.append([values[c] for c in COLUMNS])
    out = step_rows(np.array(rows), np.array([0.5, 0.25]), SimpleNamespace(label="hand"))
    assert [r["iterations"] for r in out] == [3, 1]
    assert [r["G_increases"] for r in out] == [1, 0] and out[0]["G_final"] == 7.0
    assert [r["compute_time_s"] for r in out] == [0.5, 0.25]


def test_scaling_modes_give_a_run_per_rule_and_mode_but_no_seed_rule_schwarz():
    study = convergence.Study(scenario="antipodal_circle", agents=(3, 6), sigmas=(), tolerances=(), max_iterations=(),
                              modes=(), steps=20, sensitivity_agents=None, rules=("nash", "seed"),
                              scaling_modes=("jacobi", "schwarz"))
    configs = study.scaling_configs()
    assert [(c.bargaining, c.mode, c.n_agents) for c in configs] == [
        ("nash", "jacobi", 3), ("nash", "jacobi", 6), ("nash", "schwarz", 3), ("nash", "schwarz", 6),
        ("seed", "jacobi", 3), ("seed", "jacobi", 6)]
    assert [study.primary(c) for c in configs] == [True, True, False, False, False, False]
    assert configs[2].rule == "nash (schwarz blocks)" and len({c.label for c in configs}) == 6
    assert [c.mode for c in replace(study, scaling_modes=()).scaling_configs()] == ["jacobi"] * 4  # the scenario's
    capped = replace(study, modes_max_agents=3).scaling_configs()  # the second mode up to N = 3, the first at all N
    assert [(c.bargaining, c.mode, c.n_agents) for c in capped] == [
        ("nash", "jacobi", 3), ("nash", "jacobi", 6), ("nash", "schwarz", 3), ("seed", "jacobi", 3), ("seed", "jacobi", 6)]


def test_a_stopped_study_resumes_its_flight_and_keeps_its_finished_runs(tmp_path, monkeypatch):
    from .test_checkpoint import _stop_after

    path = write(tmp_path, THREE)
    study = convergence.Study(scenario=str(path), agents=(3,), sigmas=(), tolerances=(), max_iterations=(),
                              modes=(), steps=40, sensitivity_agents=3, optimality_max_agents=3,
                              optimality_samples=3, checkpoint_every_s=1e-9)
    config = study.baseline(3)
    whole = convergence.run_config(replace(study, checkpoint_every_s=0.0), config, tmp_path / "whole")
    _stop_after(monkeypatch, 25)
    with pytest.raises(RuntimeError, match="stopped at step 25"):
        convergence.run_config(study, config, tmp_path / "again")
    assert (tmp_path / "again" / "checkpoints" / f"{config.label}.pkl").exists()
    monkeypatch.undo()
    resumed = convergence.run_config(study, config, tmp_path / "again")
    for name in ("trajectory.csv", "bargaining.csv"):
        assert ((tmp_path / "again" / "runs" / config.label / name).read_text()
                == (tmp_path / "whole" / "runs" / config.label / name).read_text())
    # the conflict steps recorded before the stop came back with the checkpoint
    assert len(resumed.optimality) == len(whole.optimality) == 3
    assert [o["step"] for o in resumed.optimality] == [o["step"] for o in whole.optimality]
    np.testing.assert_array_equal([o["gap"] for o in resumed.optimality], [o["gap"] for o in whole.optimality])
    # a finished run's output waits in checkpoints/ for the report: the same study started again takes it
    job = (study, config, tmp_path / "third")
    _, first, kept = convergence._run_one(job)
    assert not kept
    _, again, kept = convergence._run_one(job)
    assert kept and again.wall_s == first.wall_s
    done = tmp_path / "third" / "checkpoints" / f"{config.label}.done.pkl"
    assert convergence._finished(done, convergence._finished_key(replace(study, samples=2), config)) is None
