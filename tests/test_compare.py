"""`nbsdmpc compare` end to end on a small scenario, and the centralized NLP against an independent solve."""

import json

import casadi as ca
import numpy as np

from nbsdmpc.cli import main
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.problem.reference import build

from .conftest import TINY_DI, TINY_UNICYCLE, write

SHORT = TINY_UNICYCLE.replace("duration = 12.0", "duration = 3.0").replace("at = 6.0", "at = 2.0")


def test_compare_writes_every_file(tmp_path, capsys):
    path = write(tmp_path, SHORT)
    out = tmp_path / "report"
    code = main(["compare", str(path), "--planners", "nbs,central,decentral", "--out", str(out), "--workers", "1"])
    assert code in (0, 1)
    for name in ("report.md", "metrics.csv", "metrics.json", "trajectories.png", "separation.png",
                 "tracking.png", "energy.png", "iterations.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    rows = json.loads((out / "metrics.json").read_text())
    assert [r["planner"] for r in rows] == ["nbs", "central", "decentral"]
    for r in rows:
        assert (out / "runs" / r["planner"] / "trajectory.csv").is_file()
        assert main(["check", str(out / "runs" / r["planner"])]) in (0, 1)
    text = (out / "report.md").read_text()
    assert "| NBS-DMPC |" in text and "| Centralized MPC |" in text and "Centralized MPC took" in text
    assert len((out / "metrics.csv").read_text().splitlines()) == 4


def test_compare_reports_a_planner_that_cannot_run(tmp_path):
    text = SHORT.replace("[assignment]", "[cost]\nformation = 1.0\n\n[assignment]")
    out = tmp_path / "report"
    main(["compare", str(write(tmp_path, text)), "--planners", "central,decentral", "--out", str(out)])
    rows = json.loads((out / "metrics.json").read_text())
    assert "error" in rows[0] and "formation" in rows[0]["error"]
    assert "not applicable" in (out / "report.md").read_text()


def test_compare_bad_planner_name_is_exit_2(tmp_path, capsys):
    assert main(["compare", str(write(tmp_path, SHORT)), "--planners", "nbs,centrl"]) == 2
    assert 'did you mean "central"' in capsys.readouterr().err


def test_centralized_matches_an_independent_solve(tmp_path):
    """Two double integrators, one control step: our centralized NLP against the same problem written
    independently with casadi.Opti."""
    text = TINY_DI.replace("count = 4", "count = 2")
    sc = scenario.load(write(tmp_path, text))
    planner = make_planner("central", collision="distance")  # the sample-distance rule the Opti twin writes
    planner.reset(sc, build(sc), np.random.default_rng(0))
    model = sc.make_model()
    x0 = model.initial_states(sc.starts, sc.starts)
    u0 = model.rest_inputs(2)
    inputs, info = planner.step(0, x0, u0)

    H, dt, a, v = sc.horizon, sc.dt, sc.limits["a_max"], sc.limits["v_max"]
    refs = build(sc).positions((np.arange(1, H + 1)) * dt)
    d_hard = sc.d_safe * 1.05
    opti = ca.Opti()
    P = [opti.variable(3, H + 1) for _ in range(2)]
    V = [opti.variable(3, H + 1) for _ in range(2)]
    A = [opti.variable(3, H) for _ in range(2)]
    cost = 0
    for i in range(2):
        opti.subject_to(P[i][:, 0] == sc.starts[i])
        opti.subject_to(V[i][:, 0] == 0)
        for h in range(H):
            opti.subject_to(P[i][:, h + 1] == P[i][:, h] + dt * V[i][:, h] + dt**2 / 2 * A[i][:, h])
            opti.subject_to(V[i][:, h + 1] == V[i][:, h] + dt * A[i][:, h])
            cost += ca.sumsqr(refs[h, i] - P[i][:, h + 1]) + ca.sumsqr(A[i][:, h])
        opti.subject_to(opti.bounded(-a, ca.vec(A[i]), a))
        opti.subject_to(opti.bounded(-v, ca.vec(V[i]), v))
    for h in range(1, H + 1):
        rel = (P[0][:, h] - P[1][:, h]) / ca.DM([1.0, 1.0, sc.downwash])
        opti.subject_to(ca.sumsqr(rel) >= d_hard**2)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10})
    sol = opti.solve()
    expected = np.array([np.asarray(sol.value(A[i][:, 0])).ravel() for i in range(2)])
    np.testing.assert_allclose(inputs, expected, atol=1e-4)


def test_compare_of_a_transition_sets_nbs_beside_the_qp_dmpc_and_seed_004(tmp_path):
    out = tmp_path / "report"
    path = write(tmp_path, TINY_DI.replace("duration = 10.0", "duration = 4.0"))
    main(["compare", str(path), "--planners", "nbs,qp-dmpc,scp", "--out", str(out), "--workers", "1"])
    rows = {r["planner"]: r for r in json.loads((out / "metrics.json").read_text())}
    assert rows["qp-dmpc"]["compute_time_total_s"] > 0
    text = (out / "report.md").read_text()
    assert "Beside seed 004's computation times" in text and "seed 003's published" not in text
    assert f"| qp-dmpc | {rows['qp-dmpc']['compute_time_total_s']:.2f} / 0.5 |" in text
    assert "Against the QP DMPC, NBS-DMPC flew" in text


def test_reports_say_what_ran_and_explain_counted_failures(tmp_path):
    """A fleet size other than the file's is said beside the file's description, and a report's reading
    explains the solver failures its table counts and says when a run was stopped before its end."""
    import nbsdmpc
    from nbsdmpc.studies.compare import _reading

    sc = nbsdmpc.load_scenario("antipodal_circle", n_agents=8)
    assert sc.description.endswith("(here with N = 8 drones instead of the file's 20)")
    assert "instead of" not in nbsdmpc.load_scenario("antipodal_circle").description
    tiny = scenario.load(write(tmp_path, SHORT))
    row = {"planner": "central", **nbsdmpc.simulate(tiny, planner="decentral", steps=10, workers=1).metrics}
    assert not any("solver failures" in line for line in _reading(tiny, {"central": row}))
    row["solver_failures"] = 4
    text = " ".join(_reading(tiny, {"central": row}))
    assert "Centralized MPC had 4 solver failures in 20 drone-steps (20.00 %)" in text and "fallback" in text
    assert "stopped" not in text
    row["complete"] = False  # interrupted (Ctrl-C, SIGTERM): the report says so instead of "did not arrive"
    text = " ".join(_reading(tiny, {"central": row}))
    assert f"Centralized MPC was stopped after 10 of {tiny.n_steps} control steps" in text
    assert "did not succeed (stopped before the end" in text
