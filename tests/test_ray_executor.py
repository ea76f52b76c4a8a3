"""Ray executor: the same bargaining as in one process, actors per rank, one-line errors (exit 2). The error
tests need no Ray and run everywhere; the others skip where Ray is not installed."""

import os
import socket
import sys

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.ocp.parallel import RayExecutor, SolverSpec, make_executor, start_ray
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate

from .conftest import write
from .test_bargaining import CROSSING

# four unicycles 20 m apart cross in the middle: they bargain (4 iterations) from step 6 on
NEAR = CROSSING.replace("[-20.0,", "[-10.0,").replace("[20.0,", "[10.0,").replace("20.0, 100.0", "10.0, 100.0")
STEPS = 12


@pytest.fixture(scope="module")
def ray_session():
    """One small local Ray for the module (2 CPUs, no dashboard), shut down afterwards if we started it; the
    ray module. Skips the tests that need it where Ray is not installed."""
    ray = pytest.importorskip("ray")
    started = start_ray(None, 2)
    yield ray
    if started:
        ray.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_address_is_one_line_exit_2(tmp_path, capsys):
    path = write(tmp_path, NEAR)
    code = main(["run", str(path), "--executor", "ray", "--address", f"127.0.0.1:{_free_port()}",
                 "--steps", "1", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("nbsdmpc: error: --address: cannot reach Ray at 127.0.0.1:")
    assert err.count("\n") == 1 and not (tmp_path / "run").exists()


def test_ray_missing_or_address_without_ray_is_exit_2(tmp_path, capsys, monkeypatch):
    path = write(tmp_path, NEAR)
    assert main(["run", str(path), "--address", "10.0.0.1:6379", "--steps", "1", "--out", str(tmp_path / "a")]) == 2
    assert "--address: only with --executor ray" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    assert main(["run", str(path), "--executor", "ray", "--steps", "1", "--out", str(tmp_path / "b")]) == 2
    assert "Ray is not installed" in capsys.readouterr().err


@pytest.mark.parametrize("line,fragment", [
    ('executor = "rya"', 'planner.nbs.executor: unknown executor "rya" (did you mean "ray"?)'),
    ('address = "10.0.0.1:6379"', 'planner.nbs.address: only with executor "ray"'),
])
def test_bad_executor_settings_are_exit_2(tmp_path, capsys, line, fragment):
    path = write(tmp_path, NEAR + f"\n[planner.nbs]\n{line}\n")
    assert main(["run", str(path), "--steps", "1", "--out", str(tmp_path / "run")]) == 2
    assert fragment in capsys.readouterr().err


def test_nbs_on_ray_actors_equals_serial(tmp_path, ray_session):
    sc = scenario.load(write(tmp_path, NEAR))
    serial = simulate(sc, make_planner("nbs", workers=1), n_steps=STEPS, progress=False)
    on_ray = simulate(sc, make_planner("nbs", workers=2, executor="ray"), n_steps=STEPS, progress=False)
    assert max(i.iterations for i in serial.infos) >= 2  # bargaining happened, with warm starts per actor
    assert [i.iterations for i in on_ray.infos] == [i.iterations for i in serial.infos]
    np.testing.assert_array_equal(on_ray.states, serial.states)
    np.testing.assert_array_equal(on_ray.inputs, serial.inputs)
    for a, b in zip(on_ray.infos, serial.infos):
        np.testing.assert_array_equal(a.log, b.log)
        np.testing.assert_array_equal(a.predictions, b.predictions)


def test_actors_per_rank_and_cpu_limit(tmp_path, ray_session):
    sc = scenario.load(write(tmp_path, NEAR))
    fleet_spec = _spec(sc)
    executor = make_executor(fleet_spec, 0, 4, "ray")  # 0: one actor per CPU of the (2-CPU) Ray
    try:
        assert isinstance(executor, RayExecutor) and len(executor.actors) == 2
        pids = ray_session.get([a.__ray_call__.remote(lambda self: os.getpid()) for a in executor.actors])
        assert len(set(pids)) == 2 and os.getpid() not in pids  # two actor processes, not this one
    finally:
        executor.close()
    assert ray_session.is_initialized()  # the module's session: not ours to shut down
    with pytest.raises(InputError, match="3 Ray actors need 3 CPUs"):
        make_executor(fleet_spec, 3, 4, "ray")


def test_cli_run_on_ray_writes_a_run(tmp_path, ray_session):
    path = write(tmp_path, NEAR)
    out = tmp_path / "run"
    code = main(["run", str(path), "--executor", "ray", "--workers", "2", "--steps", "3", "--out", str(out)])
    assert code in (0, 1) and (out / "trajectory.csv").is_file() and (out / "bargaining.csv").is_file()


def _spec(sc) -> SolverSpec:
    """The local OCP recipe of scenario `sc` as the fleet builds it."""
    from nbsdmpc.planners.fleet import Fleet, LocalSettings
    from nbsdmpc.problem.reference import build

    fleet = Fleet(sc, build(sc), LocalSettings(workers=1))
    try:
        return SolverSpec(fleet.model.name, sc.dt, dict(fleet.model.limits), fleet.shape)
    finally:
        fleet.close()
