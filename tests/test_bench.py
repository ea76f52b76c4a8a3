"""`nbsdmpc bench` end to end on tiny fleets: files, fields, checked runs (no timing assertions)."""

import json

import numpy as np
import pytest

from nbsdmpc.cli import main
from nbsdmpc.errors import InputError
from nbsdmpc.studies.bench import ABLATIONS, BenchSettings, bench, parse_agents, ray_installed, scaled_show, scaling_exponent


def test_scaled_show_keeps_slot_spacing_and_speed():
    small, large = scaled_show(50), scaled_show(200)
    assert large.workspace_max[0] == pytest.approx(4 * small.workspace_max[0])
    assert large.duration > small.duration
    assert large.n_agents == 200


def test_bench_writes_report_with_measured_rows(tmp_path):
    ablations = tuple(a for a in ABLATIONS if a[1].get("codegen") != "on")  # a compile takes seconds
    settings = BenchSettings(agents=(10, 20), central_agents=(10,), qp_agents=(10,), swap_agents=(6,), swap_steps=3,
                             steps=3, workers=1, ablation_agents=10, ablations=ablations, ray_agents=(20,))
    result = bench(tmp_path, settings, progress=lambda _: None)
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"]))
    show = {(r["planner"], r["n_agents"]) for r in result["rows"] if r["case"] == "show"}
    assert show == {("nbs", 10), ("decentral", 10), ("central", 10), ("nbs", 20), ("decentral", 20)}
    for row in result["rows"]:
        assert row["steps"] == 3 or row["case"] == "transition"
        assert row["step_median_s"] > 0 and row["collision_pairs"] == 0
        assert (tmp_path / "runs" / row["run_dir"].split("/")[-1] / "trajectory.csv").is_file()
    assert [r["variant"] for r in result["rows"] if r["case"] == "ablation"] == [v for v, _ in ablations]
    assert {r["planner"] for r in result["rows"] if r["case"] == "transition"} == {"qp-dmpc", "qp-dmpc-hard", "bvc"}
    assert {(r["planner"], r["n_agents"]) for r in result["rows"] if r["case"] == "swap"} == {("nbs", 6), ("decentral", 6)}
    assert result["nbs_scaling_exponent"] is not None
    text = (tmp_path / "bench.md").read_text()
    assert "scaling exponent" in text and "Centralized MPC against NBS-DMPC" in text and "What each choice buys" in text
    assert "Full antipodal swaps" in text
    assert (tmp_path / "time_vs_n.png").stat().st_size > 1000
    assert all(r["peak_memory_mb"] > 50 for r in result["rows"])  # Python, NumPy and CasADi at least
    ray_rows = [r for r in result["rows"] if r["case"] == "ray"]
    if ray_installed():  # the same show on Ray actors flies the same trajectories
        assert {(r["planner"], r["n_agents"]) for r in ray_rows} == {("nbs", 20), ("decentral", 20)}
        assert all(r["max_position_difference_m"] <= 1e-9 for r in ray_rows)
        assert "The cluster path" in text and "Not measured" not in text
    else:
        assert not ray_rows and "Not measured: Ray is not installed" in text


def test_antipodal_swap_starts_two_safety_distances_apart():
    from nbsdmpc.studies.bench import antipodal_swap
    for n in (20, 100):
        sc = antipodal_swap(n)
        gaps = np.linalg.norm(sc.starts - np.roll(sc.starts, 1, axis=0), axis=1)
        assert sc.n_agents == n and gaps.min() >= 2 * sc.d_safe - 1e-9
        assert np.allclose(sc.show[0].slots, sc.starts * [-1, -1, 1], atol=1e-9)  # the antipodes


def test_scaling_exponent_of_a_power_law():
    rows = [{"n_agents": n, "step_median_s": 0.01 * n**1.1} for n in (25, 50, 100)]
    assert scaling_exponent(rows) == pytest.approx(1.1)


def test_bad_agent_lists_are_input_errors(capsys, tmp_path):
    with pytest.raises(InputError, match="--agents"):
        parse_agents("25,x", "--agents")
    assert main(["bench", "--central-agents", "1"]) == 2
    assert "--central-agents" in capsys.readouterr().err
    out = tmp_path / "bench"
    assert main(["bench", "--agents", "10,20", "--ray-agents", "30", "--out", str(out)]) == 2
    assert "--ray-agents: expected fleet sizes among --agents (10, 20), got 30" in capsys.readouterr().err
    assert not out.exists()


def test_interrupted_bench_keeps_finished_runs(tmp_path, monkeypatch):
    import dataclasses

    from nbsdmpc.studies import bench as bench_mod

    real, calls = bench_mod.simulate, []

    def interrupted_second(scenario, planner, **kw):  # the real run; the second one as if Ctrl-C hit it
        calls.append(planner.name)
        result = real(scenario, planner, **kw)
        return dataclasses.replace(result, complete=len(calls) < 2)

    monkeypatch.setattr(bench_mod, "simulate", interrupted_second)
    settings = BenchSettings(agents=(10, 20), central_agents=(), qp_agents=(10,), swap_agents=(), steps=2, workers=1,
                             ray_agents=())
    with pytest.raises(KeyboardInterrupt):
        bench(tmp_path, settings, progress=lambda _: None)
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert len(saved["rows"]) == 2 and saved["complete"] is False
    assert "incomplete" in (tmp_path / "bench.md").read_text()


def test_bench_command_end_to_end(tmp_path, capsys):
    """`nbsdmpc bench` at its smallest: every section measured in one run, exit 0."""
    out = tmp_path / "bench"
    args = ["bench", "--agents", "10,20", "--central-agents", "10", "--qp-agents", "4", "--swap-agents", "2",
            "--steps", "2", "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    assert "NBS-DMPC scaling exponent" in capsys.readouterr().out
    saved = json.loads((out / "bench.json").read_text())
    assert saved["complete"]
    assert {r["case"] for r in saved["rows"]} == {"show", "swap", "transition"} | ({"ray"} if ray_installed() else set())
    text = (out / "bench.md").read_text()
    for heading in ("## Time per control step", "## Full antipodal swaps", "## QP DMPC planners"):
        assert heading in text


def test_bench_with_a_size_too_small_for_the_show_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--agents", "4", "--central-agents", "10", "--qp-agents", "4", "--swap-agents", "2",
                 "--steps", "2", "--out", str(out)]) == 2
    assert "scaled to N = 4" in capsys.readouterr().err and not out.exists()
