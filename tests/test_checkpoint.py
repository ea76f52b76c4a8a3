"""Checkpoints of closed-loop runs: a run stopped and resumed flies bit for bit what it flies uninterrupted."""

import json

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim import closed_loop
from nbsdmpc.sim.checkpoint import Checkpointing
from nbsdmpc.sim.closed_loop import simulate
from tests.conftest import TINY_DI, write
from tests.test_reassign import SHOW
from tests.test_robustness import THREE, WINDY

STEPS, STOP = 12, 5
DROPOUT = SHOW + "\n[faults]\nreassign = true\ndropout = [{ agent = 1, at = 0.3 }]\n"  # re-assigned before the stop
CASES = [  # (planner, options, scenario text)
    ("nbs", {}, THREE), ("nbs", {"bargaining": "seed", "sigma_update": "fixed"}, THREE),
    ("nbs", {"solver": "ipopt"}, THREE), ("nbs", {"codegen": "on"}, THREE), ("nbs", {"workers": 2}, THREE),
    ("nbs", {"collision": "penalty"}, WINDY), ("nbs", {}, DROPOUT), ("nbs", {"mode": "schwarz"}, THREE),
    ("decentral", {}, THREE), ("central", {"warm_duals": True}, THREE),
    ("qp-dmpc", {}, TINY_DI), ("qp-dmpc-hard", {}, TINY_DI), ("bvc", {}, TINY_DI), ("scp", {}, TINY_DI),
    ("dec-scp", {}, TINY_DI),
]


def _fly(sc, name, options, checkpoint=None):
    return simulate(sc, make_planner(name, **{"workers": 1, **options}), progress=False, n_steps=STEPS,
                    checkpoint=checkpoint)


def _stopped(tmp_path, monkeypatch, sc, name: str) -> Checkpointing:
    """The checkpoint a run of `name` left, saved after every step and stopped after STOP steps."""
    checkpoint = Checkpointing(tmp_path / "run.pkl", every_s=0.0)
    _stop_after(monkeypatch, STOP)
    _fly(sc, name, {}, checkpoint)
    monkeypatch.undo()
    return checkpoint


def _stop_after(monkeypatch, step: int) -> None:
    """The next run stops (as on SIGTERM) once `step` steps are flown."""
    advance = closed_loop._advance

    def stopping(scenario, model, loop, k, reassigning):
        advance(scenario, model, loop, k, reassigning)
        if k + 1 == step:
            closed_loop.request_stop()

    monkeypatch.setattr(closed_loop, "_advance", stopping)


@pytest.mark.parametrize("name, options, text", CASES,
                         ids=[f"{n}-{'-'.join(f'{k}={v}' for k, v in o.items()) or 'default'}-{i}"
                              for i, (n, o, _) in enumerate(CASES)])
def test_a_stopped_run_resumes_bit_for_bit(tmp_path, monkeypatch, name, options, text):
    sc = scenario.load(write(tmp_path, text))
    whole = _fly(sc, name, options)
    assert whole.complete and whole.resumed_at == ()
    checkpoint = Checkpointing(tmp_path / "run.pkl", every_s=0.0)  # after every step
    _stop_after(monkeypatch, STOP)
    stopped = _fly(sc, name, options, checkpoint)
    assert not stopped.complete and len(stopped.inputs) == STOP and checkpoint.path.exists()
    monkeypatch.undo()
    resumed = _fly(sc, name, options, checkpoint)  # from the last checkpoint, written before the stop's step
    assert resumed.complete and resumed.resumed_at == (STOP - 1,) and resumed.earlier_wall_s > 0
    np.testing.assert_array_equal(resumed.states, whole.states)
    np.testing.assert_array_equal(resumed.inputs, whole.inputs)
    np.testing.assert_array_equal(np.array([i.predictions for i in resumed.infos]),
                                  np.array([i.predictions for i in whole.infos]))
    assert not checkpoint.path.exists()  # a complete run leaves none behind


def test_periodic_checkpoints_change_nothing_and_log_progress(tmp_path, monkeypatch, capsys):
    sc = scenario.load(write(tmp_path, THREE))
    whole = _fly(sc, "nbs", {})
    checkpoint = Checkpointing(tmp_path / "run.pkl", every_s=0.0)  # after every step
    saved = []
    save = closed_loop.checkpoint_mod.save
    monkeypatch.setattr(closed_loop.checkpoint_mod, "save",
                        lambda path, key, loop: (saved.append(loop["k"]), save(path, key, loop)))
    again = _fly(sc, "nbs", {}, checkpoint)
    assert saved == list(range(1, STEPS))  # none after the last step: the run is complete, the file deleted
    assert f"{checkpoint.path}: saved at step 3 of {STEPS}, " in capsys.readouterr().err  # a log: progress
    np.testing.assert_array_equal(again.states, whole.states)
    assert not checkpoint.path.exists()


def test_a_checkpoint_of_another_run_is_not_resumed(tmp_path, monkeypatch, capsys):
    sc = scenario.load(write(tmp_path, THREE))
    checkpoint = _stopped(tmp_path, monkeypatch, sc, "nbs")
    other = _fly(sc, "nbs", {"sigma": 0.02}, checkpoint)  # another setting: flown from the start
    assert other.complete and other.resumed_at == ()
    assert "checkpoint not resumed: it belongs to another scenario or planner setting" in capsys.readouterr().err


def test_an_unreadable_checkpoint_is_flown_from_the_start(tmp_path, capsys):
    sc = scenario.load(write(tmp_path, THREE))
    checkpoint = Checkpointing(tmp_path / "run.pkl")
    checkpoint.path.write_bytes(b"not a pickle")
    result = _fly(sc, "decentral", {}, checkpoint)
    assert result.complete and result.resumed_at == ()
    assert "checkpoint not resumed: it cannot be read" in capsys.readouterr().err


def test_nbsdmpc_run_resumes_its_checkpoint(tmp_path, monkeypatch, capsys):
    path = str(write(tmp_path, THREE))
    args = ["run", path, "--planner", "decentral", "--workers", "1", "--steps", str(STEPS)]
    code = main([*args, "--out", str(tmp_path / "whole")])  # 1: 12 steps do not finish the show
    checkpoint = tmp_path / "run.pkl"
    _stop_after(monkeypatch, STOP)
    main([*args, "--out", str(tmp_path / "stopped"), "--checkpoint", str(checkpoint), "--checkpoint-every", "0"])
    assert f"{checkpoint} resumes it" in capsys.readouterr().err
    monkeypatch.undo()
    assert main([*args, "--out", str(tmp_path / "resumed"), "--checkpoint", str(checkpoint)]) == code
    assert f"{checkpoint}: resuming the run at step {STOP - 1}" in capsys.readouterr().err and not checkpoint.exists()
    assert (tmp_path / "resumed" / "trajectory.csv").read_text() == (tmp_path / "whole" / "trajectory.csv").read_text()
    runs = [json.loads((tmp_path / d / "run.json").read_text()) for d in ("whole", "resumed")]
    assert runs[0]["resumed_at"] == [] and runs[1]["resumed_at"] == [STOP - 1]
    assert main([*args, "--out", str(tmp_path / "bad"), "--checkpoint", str(tmp_path)]) == 2
    assert "--checkpoint: " in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_checkpoint_of_other_code_is_not_resumed(tmp_path, monkeypatch, capsys):
    from nbsdmpc.sim import checkpoint as checkpoint_mod

    sc = scenario.load(write(tmp_path, THREE))
    checkpoint = _stopped(tmp_path, monkeypatch, sc, "decentral")
    monkeypatch.setattr(checkpoint_mod, "code_fingerprint", lambda packages: "an edited source tree")
    result = _fly(sc, "decentral", {}, checkpoint)
    assert result.complete and result.resumed_at == ()
    assert "checkpoint not resumed: it was written by other code" in capsys.readouterr().err


def test_the_code_fingerprint_covers_a_plug_in_planners_package(tmp_path, monkeypatch):
    from nbsdmpc.sim.checkpoint import code_fingerprint, packages_of

    (tmp_path / "myplanner").mkdir()
    (tmp_path / "myplanner" / "__init__.py").write_text("class Mine:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import myplanner
    assert packages_of(myplanner.Mine()) == ("nbsdmpc", "baselines", "myplanner")
    before = code_fingerprint(("myplanner",))
    (tmp_path / "myplanner" / "rules.py").write_text("X = 1\n")
    code_fingerprint.cache_clear()
    assert code_fingerprint(("myplanner",)) != before and code_fingerprint(("no_such_package",)) != before


def test_a_planner_that_cannot_be_pickled_flies_without_checkpoints(tmp_path, monkeypatch, capsys):
    sc = scenario.load(write(tmp_path, THREE))
    whole = _fly(sc, "decentral", {})
    checkpoint = Checkpointing(tmp_path / "run.pkl", every_s=0.0)
    start = closed_loop._start

    def unpicklable_after_reset(*args):  # like a planner on Ray actors: fine until reset
        loop = start(*args)
        loop["planner"].hook = lambda: None
        return loop

    monkeypatch.setattr(closed_loop, "_start", unpicklable_after_reset)
    result = _fly(sc, "decentral", {}, checkpoint)
    err = capsys.readouterr().err
    assert result.complete and not checkpoint.path.exists() and err.count("checkpoint not written, none will be") == 1
    np.testing.assert_array_equal(result.states, whole.states)
    monkeypatch.undo()
    planner = make_planner("decentral", workers=1)
    planner.hook = lambda: None  # unpicklable from the start: no checkpoint is even tried
    assert simulate(sc, planner, progress=False, n_steps=STEPS, checkpoint=checkpoint).complete
    assert "checkpoints off: the planner cannot be pickled" in capsys.readouterr().err


def test_a_stopped_comparison_resumes_its_runs(tmp_path, monkeypatch):
    from nbsdmpc.studies.compare import compare

    sc = scenario.load(write(tmp_path, THREE.replace("duration = 12.0", "duration = 2.5").replace("at = 6.0", "at = 2.0")))
    whole = compare(sc, ["decentral", "nbs"], tmp_path / "whole", workers=1, checkpoint_every_s=0.0)
    _stop_after(monkeypatch, STOP)  # each planner's run stops after STOP steps
    compare(sc, ["decentral", "nbs"], tmp_path / "again", workers=1, checkpoint_every_s=1e-9)
    assert sorted(p.name for p in (tmp_path / "again" / "checkpoints").iterdir()) == ["decentral.pkl", "nbs.pkl"]
    monkeypatch.undo()
    resumed = compare(sc, ["decentral", "nbs"], tmp_path / "again", workers=1, checkpoint_every_s=1e-9)
    assert not (tmp_path / "again" / "checkpoints").exists()  # nothing left to resume: no directory either
    for name in ("decentral", "nbs"):
        run = json.loads((tmp_path / "again" / "runs" / name / "run.json").read_text())
        assert run["complete"] and run["resumed_at"] == [STOP - 1]
        assert ((tmp_path / "again" / "runs" / name / "trajectory.csv").read_text()
                == (tmp_path / "whole" / "runs" / name / "trajectory.csv").read_text())
        assert resumed[name]["energy_kj"] == whole[name]["energy_kj"]


def test_the_python_front_door_takes_a_checkpoint_file(tmp_path, monkeypatch):
    import nbsdmpc

    sc = scenario.load(write(tmp_path, THREE))
    whole = nbsdmpc.simulate(sc, "decentral", steps=STEPS, workers=1)
    _stop_after(monkeypatch, STOP)
    nbsdmpc.simulate(sc, "decentral", steps=STEPS, workers=1, checkpoint=str(tmp_path / "run.pkl"), checkpoint_every_s=0)
    monkeypatch.undo()
    resumed = nbsdmpc.simulate(sc, "decentral", steps=STEPS, workers=1, checkpoint=str(tmp_path / "run.pkl"))
    assert resumed.resumed_at == (STOP - 1,)
    np.testing.assert_array_equal(resumed.states, whole.states)
