"""The nash bargaining rule: its pair weights, its outcome against the centralized NBS, individual
rationality by construction, and the seed rule kept as it was."""

from dataclasses import replace

import numpy as np
import pytest

from nbsdmpc.check.safety import check_run
from nbsdmpc.cli import main
from nbsdmpc.planners import nash
from nbsdmpc.io.bargaining_log import IR_TOL
from nbsdmpc.planners.nbs import NBSDMPC
from nbsdmpc.problem import reference, scenario
from nbsdmpc.sim.closed_loop import simulate
from nbsdmpc.studies.convergence import RecordingNBS, records

from .conftest import double_integrator_header, write
from .test_bargaining import CROSSING
from .test_convergence import THREE


def _gaps(planner: RecordingNBS, recorded: list, sc) -> list[float]:
    """Nash log-product gap (centralized NBS - distributed) at every recorded conflict step with something to
    bargain for (some player's gain at the centralized NBS above 1e-3 of its disagreement cost)."""
    model, sigma_inv = sc.make_model(), 1 / planner.settings.sigma
    out = []
    for rec in recorded:
        costs = nash.JointCosts(model, rec.shape, rec.problems, rec.profiles.neighbors)
        dis, fin = rec.profiles.disagreement, rec.profiles.final
        Jd, Pd = costs(np.array([s.states for s in dis]), np.array([s.inputs for s in dis]))
        d = Jd + sigma_inv * Pd
        fs, fi = np.array([s.states for s in fin]), np.array([s.inputs for s in fin])
        Jf, Pf = costs(fs, fi)
        B = nash.players(Pd)
        central = nash.solve(costs, d, sigma_inv, B, fs, fi)
        assert central.success, central.status
        if np.max(d[B] - central.Jhat[B]) > 1e-3 * np.max(np.abs(d[B])):
            out.append(central.log_product - nash.log_product(d, Jf + sigma_inv * Pf, B))
    return out


def test_pair_weights_follow_the_gain_ratio():
    planner = NBSDMPC()
    planner.configure(scenario.load("antipodal_circle"))

    class Fleet:  # only what _pair_weights reads
        n, M = 3, 2
    planner.fleet = Fleet()
    d = np.array([10.0, 10.0, 10.0])
    jhat = np.array([8.0, 9.0, 10.0])  # gains 2, 1, 0 (floored at 1e-3 * 10)
    weight = planner._pair_weights(d, jhat, [np.array([1, 2]), np.array([0]), np.array([0])])
    np.testing.assert_allclose(weight[0], [1 + 2 / 1, 1 + 100.0])  # 2 / 0.01 = 200, capped at weight_cap
    np.testing.assert_allclose(weight[1], [1 + 1 / 2, 1.0])  # the unused slot keeps weight 1 (masked anyway)
    np.testing.assert_allclose(weight[2], [1 + 0.01 / 2, 1.0])


def test_nash_rule_reaches_the_central_nbs_on_three_drones_and_the_seed_rule_does_not(tmp_path):
    sc = scenario.load(write(tmp_path, THREE))
    gaps = {}
    for rule in ("nash", "seed"):
        planner = RecordingNBS(True, workers=1, bargaining=rule)
        result = simulate(sc, planner, n_steps=60, progress=False)
        assert len(records(result)) >= 10, "the three drones never came into conflict"
        gaps[rule] = _gaps(planner, records(result), sc)
        if rule == "nash":
            assert sum(i.ir_fallbacks for i in result.infos) == 0
    # measured: nash median 0.008 over 28 steps (the distributed product within 0.8 % of the NBS's), p90 0.74;
    # seed median 8.1 over 26
    assert np.median(gaps["nash"]) <= 0.05, gaps["nash"]
    assert np.median(gaps["seed"]) > 4 * np.median(gaps["nash"]), gaps


def test_schwarz_blocks_reach_the_central_nbs_and_stay_safe_and_rational(tmp_path):
    """mode = "schwarz" on three drones: every block holds all three, so each step's outcome is the NBS."""
    sc = scenario.load(write(tmp_path, THREE))
    planner = RecordingNBS(True, workers=1, mode="schwarz")
    result = simulate(sc, planner, n_steps=60, progress=False)
    assert len(records(result)) >= 10, "the three drones never came into conflict"
    gaps = _gaps(planner, records(result), sc)
    # measured: every gap below 2.2e-4, Ipopt's tolerance (Jacobi on the same scenario: median 0.008, max 3.1)
    assert max(gaps) <= 1e-3, gaps
    assert sum(i.ir_fallbacks for i in result.infos) == 0
    assert sum(i.failed_solves for i in result.infos) == 0
    out = tmp_path / "run"  # the same flight through the CLI, judged by the continuous-time checker
    main(["run", str(write(tmp_path, THREE + 'mode = "schwarz"\n')), "--planner", "nbs", "--out", str(out)])
    assert check_run(out).ok


DI3 = double_integrator_header("di3", 8.0) + """\
[agents]
count = 3
start = { pattern = "points", positions = [[-1.5, 0.0, 1.5], [0.75, 1.3, 1.5], [0.75, -1.3, 1.5]] }

[[show]]
at = 0.0
formation = { pattern = "points", positions = [[1.5, 0.0, 1.5], [-0.75, -1.3, 1.5], [-0.75, 1.3, 1.5]] }
profile = "step"

[assignment]
method = "fixed"

[planner.nbs]
workers = 1
"""  # three double integrators swap places through the middle of a 4 m box


def test_schwarz_blocks_reach_the_central_nbs_on_the_double_integrator(tmp_path):
    """The block NLP is model-agnostic: on three swapping double integrators it also lands on the NBS."""
    sc = scenario.load(write(tmp_path, DI3, "di3.toml"))
    planner = RecordingNBS(True, workers=1, mode="schwarz")
    result = simulate(sc, planner, n_steps=40, progress=False)
    gaps = _gaps(planner, records(result), sc)
    assert len(gaps) >= 3, "the three drones had nothing to bargain for"
    # measured: median 1.6e-4, max 0.052 over 4 steps (Jacobi on the same flight: median 0.117, max 0.49)
    assert np.median(gaps) <= 0.01 and max(gaps) <= 0.1, gaps
    assert sum(i.ir_fallbacks for i in result.infos) == 0
    assert sum(i.failed_solves for i in result.infos) == 0
    assert result.safety.ok  # the continuous-time checker


def test_dropping_block_solvers_changes_nothing_but_memory(monkeypatch):
    """The block solvers are a cache: keeping only the last one used flies the same trajectory bit for bit
    (crossing_flows N = 6 meets two block structures in 120 steps)."""
    from nbsdmpc.planners import neighbourhood
    sc = scenario.load("crossing_flows", n_agents=6)
    planner = NBSDMPC(workers=1, mode="schwarz")
    kept = simulate(sc, planner, n_steps=120, progress=False)
    assert len(planner.neighbourhoods._solvers) >= 2, "one structure: nothing would be dropped"
    monkeypatch.setattr(neighbourhood, "SOLVERS_KEPT", 1)
    planner = NBSDMPC(workers=1, mode="schwarz")
    dropped = simulate(sc, planner, n_steps=120, progress=False)
    assert len(planner.neighbourhoods._solvers) == 1
    np.testing.assert_array_equal(kept.inputs, dropped.inputs)


def test_a_block_nlp_prices_every_drone_of_its_game_by_its_whole_costs(monkeypatch):
    """The other drones of A_c enter a block NLP by their Jhat in the profile and the change the members'
    new tracks make in their slots: at moved member plans the NLP's rows hold each drone's whole Jhat."""
    from nbsdmpc.planners import neighbourhood
    solve, checked = neighbourhood.Neighbourhoods.solve, []

    def check(self, block, states, inputs, tracks, jhat):
        key, (order, only_tracks) = self._structure(block)
        if not checked and len(order) > len(block):
            b, n = len(block), len(order)
            w = np.concatenate([states.reshape(len(states), -1), inputs.reshape(len(inputs), -1)], axis=1)
            p = self.parameters(key, order, only_tracks, w, tracks)
            moved, new = w.copy(), tracks.copy()  # each member onto the plan of one of the others: they meet
            moved[block] = w[order[b + np.arange(b) % (n - b)]] + np.random.default_rng(0).normal(scale=0.1, size=moved[block].shape)
            for j in block:
                new[j] = np.asarray(self.track(moved[j], self.numeric[j][self.offset["altitude"]])).reshape(-1, 3)
            players = np.array(key[-1], bool)
            s = np.ones(players.sum())
            g = np.asarray(self._solver(key).get_function("nlp_g")(np.concatenate([moved[block].ravel(), s]), p)).ravel()
            rows = g[-n:]
            d = self.d[order]
            found = np.concatenate([rows[: players.sum()] - s + d[players], rows[players.sum():] + d[~players]])
            expected = self._profile_costs(order, moved, new)
            assert np.max(np.abs(expected[b:] - self._profile_costs(order[b:], w, tracks))) > 1.0  # they pay for it
            np.testing.assert_allclose(found, np.concatenate([expected[players], expected[~players]]), rtol=1e-9, atol=1e-9)
            checked.append(n - b)
        return solve(self, block, states, inputs, tracks, jhat)

    monkeypatch.setattr(neighbourhood.Neighbourhoods, "solve", check)
    simulate(scenario.load("crossing_flows", n_agents=10), NBSDMPC(workers=1, mode="schwarz"), n_steps=60,
             progress=False)
    assert checked, "no block with other drones in its game"


def test_fallback_makes_every_outcome_individually_rational(tmp_path):
    """Plain Jacobi (relaxation 1) overshoots where four drones cross: players that would lose fly their
    disagreement plans (and pull their neighbours back while they still lose), so none loses."""
    sc = scenario.load(write(tmp_path, CROSSING + "\n[planner.nbs]\nworkers = 1\n"))

    class Watched(NBSDMPC):
        def step(self, k, states, u_prev):
            inputs, info = super().step(k, states, u_prev)
            last = self.last_step
            back = [i for i, (f, d) in enumerate(zip(last.final, last.disagreement)) if np.array_equal(f.inputs, d.inputs)]
            fallbacks.append((info.ir_fallbacks, len(back)))
            final = info.log[info.log[:, 1] == info.iterations]
            losses.append(np.max((final[:, 4] - final[:, 7]) / np.maximum(1.0, np.abs(final[:, 7]))))
            return inputs, info

    fallbacks, losses = [], []
    # patience off: flying the best profile of the step leaves nobody worse off here, so nothing to fall back from
    result = simulate(sc, Watched(workers=1, max_iterations=2, relaxation=1.0, patience=0), n_steps=50, progress=False)
    assert sum(f for f, _ in fallbacks) > 0, "nobody lost: the test no longer exercises the fallback"
    assert all(back >= f for f, back in fallbacks)
    assert max(losses) <= IR_TOL
    from nbsdmpc.io.bargaining_log import summarize
    assert summarize(np.vstack([i.log for i in result.infos]))["individual_rationality_share"] == 1.0


def test_patience_flies_the_best_profile_and_stops_early(tmp_path):
    """Plain Jacobi oscillates where four drones cross, so the bargaining runs to max_iterations. With
    patience it stops after that many iterations without a better Nash log-product, and the outcome flown
    (a step's last log rows) is the best profile of the step (where no drone fell back)."""
    sc = scenario.load(write(tmp_path, CROSSING + "\n[planner.nbs]\nworkers = 1\n"))
    runs = {}
    for patience in (0, 1):
        result = simulate(sc, NBSDMPC(max_iterations=8, relaxation=1.0, patience=patience), n_steps=50, progress=False)
        runs[patience] = result.infos
    mean = {p: np.mean([i.iterations for i in infos]) for p, infos in runs.items()}
    assert mean[1] < mean[0], mean
    checked = 0
    for info in runs[1]:
        if info.iterations < 2 or info.ir_fallbacks:
            continue
        product = {int(p): info.log[info.log[:, 1] == p][0, -1] for p in np.unique(info.log[:, 1])}
        assert product[info.iterations] >= max(product.values()) - 1e-9 * max(1.0, abs(max(product.values())))
        checked += 1
    assert checked >= 5, "too few bargaining steps to check"
    from nbsdmpc.io.bargaining_log import summarize
    assert summarize(np.vstack([i.log for i in runs[1]]))["individual_rationality_share"] == 1.0


def test_colored_batches_are_a_colouring_of_the_neighbour_graph():
    """mode = "colored": every drone in one batch, no two neighbours (either way round) in the same one,
    and no more batches than the largest degree + 1 (greedy colouring); Jacobi is one batch, Gauss-Seidel
    one drone per batch."""
    rng = np.random.default_rng(3)
    n = 40
    neighbors = [np.sort(rng.choice(np.delete(np.arange(n), i), size=rng.integers(0, 6), replace=False))
                 for i in range(n)]
    adjacent = {(int(i), int(j)) for i, nb in enumerate(neighbors) for j in nb}
    adjacent |= {(j, i) for i, j in adjacent}
    planner = NBSDMPC()
    planner.configure(scenario.load("crossing_flows"))
    orders = {}
    for mode in ("jacobi", "gauss-seidel", "colored"):
        planner.bargain = replace(planner.bargain, mode=mode)
        orders[mode] = planner._order(neighbors)
    assert [list(b) for b in orders["jacobi"]] == [list(range(n))]
    assert [list(b) for b in orders["gauss-seidel"]] == [[i] for i in range(n)]
    batches = orders["colored"]
    assert sorted(int(i) for b in batches for i in b) == list(range(n))
    degree = max(sum(1 for a, _ in adjacent if a == i) for i in range(n))
    assert len(batches) <= degree + 1
    for b in batches:
        assert not any((int(i), int(j)) in adjacent for i in b for j in b)


def test_colored_colours_only_drones_within_the_penalty_reach():
    """Given the proposals, neighbours farther apart than the penalty's reach solve in the same batch (neither
    problem depends on the other's plan); the two that come close are in different batches, in index order."""
    sc = scenario.load("crossing_flows", n_agents=6)
    planner = NBSDMPC(mode="colored", workers=1)
    planner.reset(sc, reference.build(sc), np.random.default_rng(0))
    try:
        H = sc.horizon
        proposals = np.zeros((6, H + 1, 3))
        proposals[:, :, 0] = 100.0 * np.arange(6)[:, None]  # 100 m apart
        proposals[4, :, 0] = proposals[1, :, 0] + 0.5 * sc.d_safe  # drone 4 beside drone 1
        neighbors = [np.delete(np.arange(6), i) for i in range(6)]
        batches = [list(map(int, b)) for b in planner._order(neighbors, proposals)]
    finally:
        planner.close()
    assert batches == [[0, 1, 2, 3, 5], [4]]
    assert len(planner._order(neighbors)) == 6  # without proposals: the whole neighbour graph, all adjacent


def _wasted(info) -> bool:
    """Whether a step flew a smaller Nash product than one of its bargaining iterations in which nobody lost
    (a step's last log rows are the outcome flown, the rows before them the iterations' profiles)."""
    log, last = info.log, info.iterations
    flown = log[log[:, 1] == last][0, -1]
    rational = [rows[0, -1] for rows in (log[log[:, 1] == p] for p in range(last))
                if np.all(rows[:, 4] <= rows[:, 7] + IR_TOL * np.maximum(1.0, np.abs(rows[:, 7])))]
    return max(rational, default=-np.inf) > flown + IR_TOL * max(1.0, abs(flown))


def test_rational_best_flies_no_worse_than_the_best_profile_nobody_lost_in():
    """Ten drones of the scaled star_to_spiral bargain at steps 100-130, where falling back cascades: by
    default 4 steps fly a made-rational profile worse than one the bargaining had passed in which nobody
    lost (the bench's case); with rational_best none does, fewer drones fall back, and all stay safe and
    individually rational."""
    sc = scenario.load("star_to_spiral", n_agents=10, scaled=True)
    runs = {rb: simulate(sc, NBSDMPC(rational_best=rb, workers=1), n_steps=130, progress=False)
            for rb in (False, True)}
    wasted = {rb: sum(_wasted(i) for i in r.infos if i.iterations) for rb, r in runs.items()}
    fallbacks = {rb: sum(i.ir_fallbacks for i in r.infos) for rb, r in runs.items()}
    assert wasted[False] > 0 and wasted[True] == 0, wasted
    assert fallbacks[True] < fallbacks[False], fallbacks
    for result in runs.values():
        assert result.metrics["collision_pairs"] == 0
        assert result.metrics["individual_rationality_share"] == 1.0


@pytest.mark.parametrize("key,value,fragment", [
    ("bargaining", '"nbs"', 'planner.nbs.bargaining: unknown value "nbs"'),
    ("weight_cap", "0.0", "planner.nbs.weight_cap: expected a number > 0"),
    ("solve_iterations", "-1", "planner.nbs.solve_iterations: expected an integer >= 0"),
    ("patience", "-1", "planner.nbs.patience: expected an integer >= 0"),
    ("backtrack", "-1", "planner.nbs.backtrack: expected an integer >= 0"),
    ("relaxation", "1.5", "planner.nbs.relaxation: a value above 1 .* needs"),
    ("relaxation", "2.5", "planner.nbs.relaxation: expected a number > 0 and <= 2"),
    ("mode", '"schwarz"\nbargaining = "seed"', 'planner.nbs.mode: "schwarz" .* needs bargaining = "nash"'),
])
def test_bad_rule_settings(tmp_path, key, value, fragment):
    from nbsdmpc.errors import InputError
    with pytest.raises(InputError, match=fragment):  # at load: every planner table is checked
        scenario.load(write(tmp_path, THREE + f"{key} = {value}\n"))  # THREE ends in [planner.nbs]


def test_seed_rule_is_unchanged(tmp_path):
    """bargaining = "seed" flies what NBS-DMPC flew before the nash rule existed (values recorded with the
    code of commit 2b220bb, whose only rule it was)."""
    sc = scenario.load(write(tmp_path, THREE))
    result = simulate(sc, NBSDMPC(workers=1, bargaining="seed"), n_steps=60, progress=False)
    np.testing.assert_allclose(result.states[-1][:, :3], [[1.382606624, -6.053723328, -0.642835157],
                                                          [-5.934047838, 1.829566929, -2.737217468],
                                                          [4.551232526, 4.224327153, 1.451558976]], atol=1e-7)
    log = np.vstack([i.log for i in result.infos])
    assert len(log) == 453
    assert log[:, 4].sum() == pytest.approx(221414.14356664277, rel=1e-9)  # sum of Jhat over every row
    assert log[:, 6].sum() == pytest.approx(3.7243364972985242, rel=1e-9)  # sum of sigma


def test_summarize_counts_iterations_monotone_steps_and_rationality_from_a_log():
    """A hand-made log (columns bargaining_log.COLUMNS): step 0 with iterations 0..2 and G 10, 9, 9 (monotone), step 1
    with iterations 0..1 and G 5, 6 (not); the final Jhat of drone 1 in step 1 lies 1e-3 above its d = 2e6, within
    the relative tolerance (1e-9 x 2e6 = 2e-3), so no loss; 1 above it is a loss."""
    from nbsdmpc.io.bargaining_log import COLUMNS, summarize

    def row(step, iteration, agent, jhat, d, g):
        r = dict.fromkeys(COLUMNS, 0.0) | {"step": step, "iteration": iteration, "agent": agent, "Jhat": jhat, "d": d,
                                           "G": g}
        return [r[c] for c in COLUMNS]

    log = np.array([row(0, p, a, 1.0, 1.0, g) for p, g in enumerate((10.0, 9.0, 9.0)) for a in (0, 1)]
                   + [row(1, p, 0, 2.0, 2.0, g) for p, g in enumerate((5.0, 6.0))]
                   + [row(1, 0, 1, 0.0, 2e6, 0.0), row(1, 1, 1, 2e6 + 1e-3, 2e6, 0.0)])
    got = summarize(log[::-1])  # the row order does not matter: the last iteration is the largest number
    assert got == {"bargaining_iterations_mean": 1.5, "bargaining_iterations_max": 2, "g_monotone_share": 0.5,
                   "individual_rationality_share": 1.0}
    log[-1, COLUMNS.index("Jhat")] = 2e6 + 1.0
    assert summarize(log[::-1])["individual_rationality_share"] == 0.75


def test_only_connectivity_formation_or_links_make_the_neighbours_matter_beyond_the_penalty():
    from types import SimpleNamespace

    def matters(keep_connected, q_formation, links):
        fleet = SimpleNamespace(settings=SimpleNamespace(keep_connected=keep_connected),
                                scenario=SimpleNamespace(q_formation=q_formation), links=links)
        return NBSDMPC._neighbors_matter(SimpleNamespace(fleet=fleet))

    assert not matters(False, 0.0, None)
    assert matters(True, 0.0, None) and matters(False, 0.5, None) and matters(False, 0.0, object())


def _largest_fall(infos) -> float:
    """The largest fall (<= 0) of the joint profile's Nash log-product from one bargaining iteration to the
    next within a step (a step's last rows are the outcome flown, so they are left out)."""
    worst = 0.0
    for info in infos:
        product = [info.log[info.log[:, 1] == p][0, -1] for p in range(info.iterations)]
        worst = min(worst, min(np.diff(product), default=0.0))
    return worst


def test_ascent_never_lowers_the_nash_product_within_a_step(tmp_path):
    """mode = "gauss-seidel" with `ascent`: each accepted move keeps the Nash log-product of the drones it
    touches, and nobody else's costs change, so the product of the joint profile never falls from one
    iteration to the next (iteration 0, the disagreement profile, included); without it, it does."""
    sc = scenario.load(write(tmp_path, THREE))
    falls = {}
    for ascent in (False, True):
        run = simulate(sc, NBSDMPC(mode="gauss-seidel", ascent=ascent, patience=0), n_steps=60, progress=False)
        falls[ascent] = _largest_fall(run.infos)
        assert any(i.iterations > 2 for i in run.infos)
    assert falls[True] >= -1e-9
    assert falls[False] < -1e-3


def test_pattern_moves_and_over_relaxation_keep_limits_and_separation():
    """`pattern` continues the iterations' joint moves and relaxation 1.5 goes past each new solution: the
    flown inputs stay in their box and rate limits and the drones stay d_safe apart by the continuous-time
    checker (the extrapolated plans are checked)."""
    sc = scenario.load("antipodal_circle", n_agents=6)
    run = simulate(sc, NBSDMPC(mode="colored", pattern=1.0, ascent=True, relaxation=1.5, backtrack=2, workers=1),
                   n_steps=120, progress=False)
    model = sc.make_model()
    lb, ub = model.u_bounds
    assert np.all(run.inputs >= lb - 1e-9) and np.all(run.inputs <= ub + 1e-9)
    assert np.all(np.abs(np.diff(run.inputs, axis=0)) <= model.du_max + 1e-9)
    assert run.metrics["collision_pairs"] == 0 and run.metrics["min_separation_m"] >= sc.d_safe - 1e-6
    assert sum(i.iterations for i in run.infos) > 120


def test_remembered_gaps_equal_measured_ones():
    """Within a step `_gaps` measures again only where a plan or a neighbour's proposal changed: on every call
    of a bargaining run (several iterations, colored batches) it returns what measuring all would."""

    class Checked(NBSDMPC):
        calls = 0

        def _gaps(self, plans, proposals, neighbors, agents):
            out = super()._gaps(plans, proposals, neighbors, agents)
            np.testing.assert_array_equal(out, self._measured_gaps(plans, proposals, neighbors, agents))
            Checked.calls += 1
            return out

    sc = scenario.load("antipodal_circle", n_agents=6)
    run = simulate(sc, Checked(mode="colored", workers=1), n_steps=100, progress=False)
    assert Checked.calls > 200 and max(i.iterations for i in run.infos) >= 5


def test_rational_steps_keep_every_drone_at_or_above_its_disagreement_point():
    """Gauss-Seidel with `ascent` and `rational_steps`: a move is judged with its touched drones exactly, so no
    bargaining iteration leaves a drone worse off than d (iteration 0 leaves all at d) and nobody falls back;
    without `rational_steps` some iteration does."""
    sc = scenario.load("antipodal_circle", n_agents=6)
    worst = {}
    for rational in (False, True):
        run = simulate(sc, NBSDMPC(mode="gauss-seidel", ascent=True, rational_steps=rational, patience=0, workers=1),
                       n_steps=140, progress=False)
        logs = np.vstack([i.log for i in run.infos])
        d, jhat = logs[:, 7], logs[:, 4]
        worst[rational] = float(np.min((d - jhat) / np.maximum(1.0, np.abs(d))))
        if rational:
            assert sum(i.ir_fallbacks for i in run.infos) == 0
        assert any(i.iterations > 2 for i in run.infos)
    assert worst[True] >= -IR_TOL
    assert worst[False] < -1e-6


def test_backtracking_halves_refused_moves_and_keeps_the_ascent(tmp_path):
    """`backtrack`: a move that would lower the product of the drones it touches is halved and judged again;
    under Gauss-Seidel the product still never falls within a step, and some halved moves are kept."""

    class Counted(NBSDMPC):
        halved = 0

        def _ascent(self, *args, **kwargs):
            kept, (proposals, base) = super()._ascent(*args, **kwargs)
            new = args[9]
            Counted.halved += sum(s is not n and s is not base[n.agent] for s, n in zip(kept, new))
            return kept, (proposals, base)

    sc = scenario.load(write(tmp_path, THREE))
    run = simulate(sc, Counted(mode="gauss-seidel", ascent=True, backtrack=3, patience=0), n_steps=60,
                   progress=False)
    assert _largest_fall(run.infos) >= -1e-9
    assert Counted.halved > 0
