"""nbsdmpc table1 on a tiny grid: runs, aggregation, resume, jitter per seed, bad input."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.studies.table1 import TABLE_COLUMNS, Cell, Table1Config, load, run


def rows_of(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_tiny_grid_aggregates_and_resumes(tmp_path):
    config = Table1Config(scenarios=("crossing_flows",), agents=(10,), seeds=2, variants=("nbs", "decentral"),
                          steps=3, workers=1, out=tmp_path / "t1", progress=False)
    table = run(config)
    runs = rows_of(tmp_path / "t1" / "runs.csv")
    assert len(runs) == 4 and all(r["error"] == "" for r in runs)
    assert [(r["variant"], r["seed"]) for r in runs] == [("nbs", "0"), ("nbs", "1"), ("decentral", "0"),
                                                         ("decentral", "1")]
    written = rows_of(tmp_path / "t1" / "table.csv")
    assert tuple(written[0]) == TABLE_COLUMNS and [r["planner"] for r in written] == ["nbs", "decentral"]
    for row, out in zip(table, written):  # the mean and sample std of the runs' values
        values = np.array([float(r["excess_energy_kj"]) for r in runs if r["variant"] == row["planner"]])
        assert np.isclose(float(out["excess_energy_kj_mean"]), values.mean())
        assert np.isclose(float(out["excess_energy_kj_std"]), values.std(ddof=1))
        assert int(out["runs"]) == 2
    report = (tmp_path / "t1" / "report.md").read_text()
    assert "## crossing_flows, N = 10" in report and "| decentral | 142.8 | 0.32 | 2.1 | 0.3 |" in report
    assert f"numpy {np.__version__}, " in report and "casadi " in report  # the versions that flew the runs
    assert "NBS-DMPC collisions: none in 2 runs" in report and all(
        (tmp_path / "t1" / f).stat().st_size > 0 for f in ("table1.png", "table1_bars.png"))
    before = (tmp_path / "t1" / "runs.csv").read_text()
    run(config)  # resume: nothing left to do
    assert (tmp_path / "t1" / "runs.csv").read_text() == before
    run(Table1Config(**{**config.__dict__, "seeds": 3}))  # one more seed: only its runs are flown
    again = rows_of(tmp_path / "t1" / "runs.csv")
    assert len(again) == 6 and [r for r in again if r["seed"] != "2"] == runs
    run(Table1Config(**{**config.__dict__, "variants": ("nbs",), "seeds": 1}))  # a smaller grid, all done already
    report = (tmp_path / "t1" / "report.md").read_text()  # still reports every cell runs.csv holds
    assert "| decentral | 3 |" in report and "variants nbs, decentral;" in report


def test_each_seed_draws_its_own_jitter():
    a, b = (load(Cell("line_swap", 20, "nbs", seed, 0.1)) for seed in (0, 1))
    plain = load(Cell("line_swap", 20, "nbs", 0, 0.0))
    moved = np.linalg.norm(a.starts - plain.starts, axis=1)
    assert 0 < moved.max() <= 0.1 * a.d_safe + 1e-12 and not np.allclose(a.starts, b.starts)


def test_centralized_mpc_beyond_n50_flies_only_its_few_cells():
    """The default grid: centralized MPC with every seed at N = 50, above it only line_swap N = 100 with 3 seeds
    (hours a run; the Table 1 issue asks for >= 3 runs in one scenario), every other variant everywhere."""
    from nbsdmpc.studies.table1 import cells
    grid = cells(Table1Config(scenarios=("line_swap", "crossing_flows"), agents=(50, 100, 200)))
    central = sorted({(c.scenario, c.n_agents, c.seed) for c in grid if c.variant == "central"})
    assert central == sorted([(s, 50, k) for s in ("line_swap", "crossing_flows") for k in range(10)]
                             + [("line_swap", 100, k) for k in range(3)])
    assert sum(c.variant == "nbs" for c in grid) == 2 * 3 * 10


def test_bad_input_is_exit_2(tmp_path, capsys):
    assert main(["table1", "--variants", "nbz", "--out", str(tmp_path / "x")]) == 2
    assert 'unknown variant "nbz"' in capsys.readouterr().err and not (tmp_path / "x").exists()
    for beyond, says in (("line_swap:100", "expected SCENARIO:N:SEEDS"), ("line_swp:100:3", "--central-beyond: line_swp")):
        assert main(["table1", "--central-beyond", beyond, "--out", str(tmp_path / "x")]) == 2
        assert says in capsys.readouterr().err and not (tmp_path / "x").exists()
    with pytest.raises(InputError, match="--agents"):
        run(Table1Config(agents=(0,), out=tmp_path / "y"))


def _interrupt_third_step(monkeypatch) -> list:
    """Ctrl-C arrives during the next run's third control step (in the fleet's accept); the calls so far."""
    from nbsdmpc.planners.fleet import Fleet

    accept, calls = Fleet.accept, []

    def interrupted(self, *args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return accept(self, *args)

    monkeypatch.setattr(Fleet, "accept", interrupted)
    return calls


def test_an_interrupted_run_is_no_result(monkeypatch):
    """Ctrl-C arriving during the third control step: the closed loop ends the run cleanly, and run_cell
    refuses to record the partial run as the cell's result (the study stops; a restart flies it again)."""
    from nbsdmpc.studies.table1 import run_cell

    calls = _interrupt_third_step(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        run_cell(Cell("crossing_flows", 10, "decentral", 0, 0.1, steps=5))
    assert len(calls) == 3


def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    """Stopped in its third step, the run has left the checkpoint written after its second; the restart
    flies on from it, to the same metrics as a run never stopped, and counts the wall time of both sessions."""
    from nbsdmpc.studies.table1 import METRICS, checkpoint_path

    cell = Cell("crossing_flows", 10, "decentral", 0, 0.1, steps=5)
    config = Table1Config(scenarios=("crossing_flows",), agents=(10,), seeds=1, variants=("decentral",), steps=5,
                          workers=1, out=tmp_path, progress=False, checkpoint_every_s=1e-9)  # after every step
    run(Table1Config(**{**config.__dict__, "out": tmp_path / "whole", "checkpoint_every_s": 0.0}))
    whole, = rows_of(tmp_path / "whole" / "runs.csv")
    _interrupt_third_step(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        run(config)
    monkeypatch.undo()
    assert checkpoint_path(tmp_path, cell) == tmp_path / "checkpoints" / "crossing_flows_10_decentral_seed0.pkl"
    assert checkpoint_path(tmp_path, cell).exists() and not (tmp_path / "runs.csv").exists()
    run(config)
    assert not (tmp_path / "checkpoints").exists()
    resumed, = rows_of(tmp_path / "runs.csv")
    same = [k for k in METRICS if k != "compute_time_per_step_s"]
    assert {k: resumed[k] for k in same} == {k: whole[k] for k in same}
    assert resumed["error"] == "" and float(resumed["wall_time_s"]) > 0


def _runs(scenario, variant, energies, collisions=0.0):
    return [{"scenario": scenario, "n_agents": "50", "variant": variant, "seed": str(seed), "error": "",
             "excess_energy_kj": e, "tracking_error_m": 1.0, "collision_rate_pct": collisions}
            for seed, e in enumerate(energies)]


def test_verdicts_pair_the_runs_by_seed():
    """The seeds pair the runs (same start jitter): a difference that holds seed by seed is a win or a loss
    however large the spread across seeds; one that changes sign is a tie; a cell with fewer than 10 common
    seeds is left out."""
    from nbsdmpc.studies.table1 import collisions, verdicts
    base = np.linspace(10.0, 30.0, 10)  # a spread across seeds far larger than the differences
    runs = (_runs("a", "nbs", base - 1.0 + 0.01 * np.arange(10)) + _runs("a", "decentral", base)
            + _runs("b", "nbs", base + np.tile([1.0, -1.0], 5)) + _runs("b", "decentral", base)
            + _runs("c", "nbs", base + 0.5, collisions=0.5) + _runs("c", "decentral", base)
            + _runs("d", "nbs", base[:3] - 5.0) + _runs("d", "decentral", base[:3]))
    lines = verdicts(runs)
    assert lines[0].startswith("NBS-DMPC against decentralized MPC in the 3 cells")
    assert lines[1] == "- excess energy: lower in 1 (a 50); tie in 1 (b 50); higher in 1 (c 50)"
    assert lines[2] == "- tracking error: lower in 0; tie in 3 (a 50, b 50, c 50); higher in 0"
    assert verdicts(runs, "central") == []
    table = [{"scenario": s, "n_agents": 50, "planner": "nbs", "runs": 10, "collision_rate_pct_mean": c}
             for s, c in (("a", 0.0), ("c", 0.5))]
    assert collisions(table) == "NBS-DMPC collisions: in c 50 over 20 runs in 2 cells."
    from nbsdmpc.studies.table1 import ablations  # each ablation against NBS-DMPC, the same way
    runs += _runs("a", "nbs-penalty", base + 1.0, collisions=2.0)
    table.append({"scenario": "a", "n_agents": 50, "planner": "nbs-penalty", "runs": 10, "collision_rate_pct_mean": 2.0})
    said = ablations(runs, table)
    assert said[0].startswith("- `nbs-penalty` against NBS-DMPC in the 1 cell where")
    assert said[1] == "  - excess energy: lower in 0; tie in 0; higher in 1 (a 50)"
    assert said[-1] == "  - `nbs-penalty` collisions: in a 50 over 10 runs in 1 cell."


def _row(n, variant, seed, wall, error="", energy=1.0):
    from nbsdmpc.studies.table1 import RUN_COLUMNS
    return {**dict.fromkeys(RUN_COLUMNS, ""), "scenario": "line_swap", "n_agents": n, "variant": variant, "seed": seed,
            "excess_energy_kj": energy, "tracking_error_m": 0.1, "collision_rate_pct": 0.0, "min_separation_m": 6.0,
            "compute_time_per_step_s": 0.1, "success": True, "wall_time_s": wall, "error": error}


def test_merge_report_only_and_still_to_fly(tmp_path, capsys):
    """--merge adds the runs a study lacks (a finished run is kept, one that ended in an error is replaced),
    --report-only flies nothing, a missing file fails before anything is written, and the report's
    'Still to fly' counts the grid's missing runs with their hours from the measured wall times (a cell
    without a run scaled from a smaller N as N^2)."""
    from dataclasses import replace

    from nbsdmpc.studies.table1 import RUN_COLUMNS, read_runs, write_rows
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    write_rows(a / "runs.csv", [_row(20, "nbs", 0, 3600.0), _row(20, "nbs", 1, 10.0, error="boom")], RUN_COLUMNS)
    write_rows(b / "runs.csv", [_row(20, "nbs", 0, 1.0, energy=9.0), _row(20, "nbs", 1, 3600.0)], RUN_COLUMNS)
    before = (a / "runs.csv").read_text()
    assert main(["table1", "--report-only", "--merge", f"{b / 'runs.csv'},{tmp_path / 'c.csv'}", "--out", str(a)]) == 2
    assert "c.csv: --merge: no such runs.csv" in capsys.readouterr().err
    assert (a / "runs.csv").read_text() == before and not (a / "report.md").exists()
    config = Table1Config(scenarios=("line_swap",), agents=(20, 40), seeds=3, variants=("nbs", "decentral"), out=a,
                          progress=False, merge=(b / "runs.csv",), fly=False)
    run(config)
    runs = read_runs(a / "runs.csv")
    assert [(r["seed"], r["wall_time_s"], r["excess_energy_kj"], r["error"]) for r in runs] == [
        (0, "3600", "1", ""), (1, "3600", "1", "")]
    report = (a / "report.md").read_text()
    assert ("0 of the 4 cells of this invocation's grid hold all their runs; 10 runs are not in runs.csv yet; by the "
            "wall times measured so far they take about 13 run-hours, plus 6 runs with no measured time") in report
    assert "| line_swap | 20 | nbs | 2 | 1 | 1.0 |" in report
    assert "| line_swap | 40 | nbs | 0 | 3 | 12.0 (from N = 20) |" in report
    assert "| line_swap | 40 | decentral | 0 | 3 | no run yet |" in report
    run(replace(config, merge=(), seeds=2, variants=("nbs",), agents=(20,)))
    assert "## Still to fly" not in (a / "report.md").read_text()  # that grid is complete


def test_a_log_gets_one_line_per_run(tmp_path, capsys):
    """Without a terminal (nohup, CI) there is no progress bar: each finished run is one line of stderr."""
    run(Table1Config(scenarios=("line_swap",), agents=(10,), seeds=2, variants=("decentral",), steps=2,
                     workers=1, out=tmp_path / "t1"))
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("table1: ")]
    assert [line.split(" s, ")[0].rsplit(": ", 1)[0] for line in lines] == [
        "table1: 1/2 line_swap N = 10 decentral seed 0", "table1: 2/2 line_swap N = 10 decentral seed 1"]
    assert all(line.endswith(" m") and "% collided, closest" in line for line in lines)


def test_runs_in_this_process_have_one_blas_thread(tmp_path):
    """With one worker the runs fly in the study's own process, with one BLAS thread as the pool's workers
    have: two studies side by side do not make each other's centralized MPC wait (a fresh process)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("CasADi's bundled OpenBLAS is checked by its Linux soname")
    code = f"""
import ctypes
from pathlib import Path
from nbsdmpc.studies.table1 import _runs
list(_runs([], 1, Path({str(tmp_path)!r}), 0.0))
print(ctypes.CDLL("libcasadi-tp-openblas.so.0").openblas_get_num_threads())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "1"
