"""nbsdmpc sweep: identical rows across executors, resume, failed trials recorded, bad input."""

import csv
import subprocess
import sys

import pytest

from nbsdmpc import cli
from nbsdmpc.errors import InputError
from nbsdmpc.studies import sweep as sweep_mod
from nbsdmpc.studies.sweep import TIME_COLUMNS, SweepConfig, sweep
from tests.conftest import TINY_UNICYCLE, write


def rows_of(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def without_times(rows):
    return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in rows]


def config(scenario, out, **kw):
    planners = kw.pop("planner", "scp")
    return SweepConfig(str(scenario), (planners,) if isinstance(planners, str) else planners, kw.pop("agents", (2, 3)), kw.pop("trials", 2),
                       out=out, progress=False, **kw)


def test_serial_and_process_give_identical_rows(tiny_di, tmp_path):
    sweep(config(tiny_di, tmp_path / "serial", executor="serial"))
    sweep(config(tiny_di, tmp_path / "process", executor="process", workers=2))
    serial, process = rows_of(tmp_path / "serial" / "sweep.csv"), rows_of(tmp_path / "process" / "sweep.csv")
    assert len(serial) == 4 and [(r["n_agents"], r["trial"], r["seed"]) for r in serial] == [
        ("2", "0", "5"), ("2", "1", "6"), ("3", "0", "5"), ("3", "1", "6")]
    assert without_times(serial) == without_times(process)
    assert all(r["success"] == "true" and r["error"] == "" for r in serial)
    assert len({r["total_length_m"] for r in serial}) == 4  # each trial its own random starts and goals
    text = (tmp_path / "serial" / "sweep.md").read_text()
    assert "| scp | 2 | 2 | 100 |" in text and (tmp_path / "serial" / "sweep.png").stat().st_size > 0


def test_several_planners_fly_the_same_trials(tiny_di, tmp_path):
    sweep(config(tiny_di, tmp_path, planner=("scp", "dec-scp"), agents=(2,), executor="serial"))
    rows = rows_of(tmp_path / "sweep.csv")
    assert [(r["planner"], r["seed"]) for r in rows] == [("dec-scp", "5"), ("dec-scp", "6"), ("scp", "5"), ("scp", "6")]
    text = (tmp_path / "sweep.md").read_text()
    assert "| scp | 2 | 2 |" in text and "| dec-scp | 2 | 2 |" in text
    with pytest.raises(InputError, match="expected distinct"):
        sweep(config(tiny_di, tmp_path / "dup", planner=("scp", "scp"), agents=(2,), executor="serial"))


def test_interrupted_sweep_resumes_without_rerunning(tiny_di, tmp_path, monkeypatch):
    ran = []
    real = sweep_mod.run_trial

    def counting(spec):
        if len(ran) == 2:
            raise KeyboardInterrupt  # Ctrl-C during the third trial
        ran.append((spec.n_agents, spec.trial))
        return real(spec)

    monkeypatch.setattr(sweep_mod, "run_trial", counting)
    with pytest.raises(KeyboardInterrupt):
        sweep(config(tiny_di, tmp_path, executor="serial"))
    first = rows_of(tmp_path / "sweep.csv")
    assert len(first) == 2 and "| scp | 2 | 2 |" in (tmp_path / "sweep.md").read_text()
    ran.clear()
    monkeypatch.setattr(sweep_mod, "run_trial", lambda spec: (ran.append((spec.n_agents, spec.trial)), real(spec))[1])
    sweep(config(tiny_di, tmp_path, executor="serial"))
    assert ran == [(3, 0), (3, 1)]  # only the missing trials
    final = rows_of(tmp_path / "sweep.csv")
    assert len(final) == 4 and final[:2] == first  # the finished rows kept as they were, times included


def test_a_failing_trial_is_recorded(tmp_path):
    """scp cannot fly unicycles: every trial raises inside its worker and becomes a failed row."""
    uni = write(tmp_path, TINY_UNICYCLE, "uni.toml")
    sweep(config(uni, tmp_path / "out", agents=(2,), trials=2, executor="process", workers=2))
    rows = rows_of(tmp_path / "out" / "sweep.csv")
    assert len(rows) == 2
    assert all(r["success"] == "false" and "InputError" in r["error"] and "double_integrator" in r["error"]
               for r in rows)
    text = (tmp_path / "out" / "sweep.md").read_text()
    assert "| 2 | 2 | 0 |" in text and "Trials that raised" in text


def test_bad_input_exits_2_and_writes_nothing(tiny_di, tmp_path, capsys):
    out = tmp_path / "never"
    for args in (["--executor", "threads"], ["--planner", "scpp"], ["--agents", "2,x"],
                 ["--address", "1.2.3.4:6379"], ["--trials", "0"]):
        assert cli.main(["sweep", str(tiny_di), "--out", str(out), *args]) == 2
        assert "\n" not in capsys.readouterr().err.strip()
    assert not out.exists()


def test_sweep_of_another_planner_in_the_same_directory_is_refused(tiny_di, tmp_path):
    sweep(config(tiny_di, tmp_path, agents=(2,), trials=1, executor="serial"))
    with pytest.raises(InputError, match="holds a sweep"):
        sweep(config(tiny_di, tmp_path, agents=(2,), trials=1, executor="serial", planner="dec-scp"))


def test_ray_missing_is_a_clear_input_error(tiny_di, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(InputError, match="Ray is not installed"):
        sweep(config(tiny_di, tmp_path / "out", agents=(2,), trials=1, executor="ray"))
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # starting a local Ray takes about a minute on the shared 2-core machine
def test_ray_gives_the_same_rows(tiny_di, tmp_path):
    pytest.importorskip("ray")
    sweep(config(tiny_di, tmp_path / "serial", executor="serial"))
    sweep(config(tiny_di, tmp_path / "ray", executor="ray", workers=2))
    assert without_times(rows_of(tmp_path / "ray" / "sweep.csv")) == without_times(
        rows_of(tmp_path / "serial" / "sweep.csv"))


def test_a_non_converged_solve_fails_the_trial(tmp_path):
    from tests.test_scp import crossing_toml
    text = crossing_toml(4) + "\n[planner.scp]\nmax_iterations = 1\n"
    sweep(config(write(tmp_path, text, "crossing.toml"), tmp_path / "out", agents=(4,), trials=1,
                 executor="serial"))
    (row,) = rows_of(tmp_path / "out" / "sweep.csv")
    assert row["failed_solves"] == "1" and row["success"] == "false" and row["arrived"] == "true"
    assert row["error"] == ""


def test_sweep_command_succeeds_and_writes_its_report(tiny_di, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", str(tiny_di), "--planner", "scp", "--agents", "2", "--trials", "2", "--executor", "serial",
                     "--out", str(out)]) == 0
    rows = rows_of(out / "sweep.csv")
    assert [(r["n_agents"], r["trial"]) for r in rows] == [("2", "0"), ("2", "1")] and all(r["success"] == "true" for r in rows)
    assert (out / "sweep.md").is_file() and str(out) in capsys.readouterr().out


@pytest.mark.parametrize("first", [True, False], ids=["before-ipopt", "after-ipopt"])
def test_study_workers_run_one_blas_thread(first):
    """The study workers' single_threaded_blas reaches the OpenBLAS that Ipopt's MUMPS loads (CasADi's own
    copy), called before or after Ipopt first ran: one thread, however many cores (a fresh process)."""
    call = "from nbsdmpc.ocp.parallel import single_threaded_blas; single_threaded_blas()"
    code = f"""
import ctypes, casadi
{call if first else ""}
x = casadi.MX.sym("x")
casadi.nlpsol("s", "ipopt", {{"x": x, "f": (x - 1) ** 2}}, {{"print_time": 0, "ipopt.print_level": 0}})(x0=0)
{"" if first else call}
print(ctypes.CDLL("libcasadi-tp-openblas.so.0").openblas_get_num_threads())  # by soname: the copy MUMPS uses
"""
    if not sys.platform.startswith("linux"):
        pytest.skip("CasADi's bundled OpenBLAS is checked by its Linux soname")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "1"
