"""Hard, recursively feasible collision constraints (nbsdmpc/ocp/separation.py): the planes' geometric
argument as a property test, recorded closed-loop runs in which every committed plan is feasible for the
local problem it seeds, withheld plans, the penalty ablation, and bad input. Every solve is real."""

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nbsdmpc.check.safety import check_run
from nbsdmpc.cli import main
from nbsdmpc.io import rundir
from nbsdmpc.models import make_model
from nbsdmpc.ocp.local import LocalSolution, OCPShape, formulate
from nbsdmpc.ocp.separation import TOLERANCE_M, Planes, chord_deviation, clearance, obstacle_planes, planes, scaling
from nbsdmpc.planners.base import make_planner
from nbsdmpc.problem import scenario
from nbsdmpc.sim.closed_loop import simulate

from .conftest import TINY_DI, double_integrator_header, unicycle_header, write

DENSE = np.linspace(0.0, 1.0, 50)  # points per interval at which the chords are checked


# ---------------------------------------------------------------- scenarios

def _points(rows) -> str:
    return json.dumps([[round(float(v), 9) for v in row] for row in rows])


def _fixed_assignment_and_planners(extra: str) -> str:
    """The scenario tail of the swaps: fixed assignment, serial decentral and nbs with `extra` settings."""
    return f"""\
[assignment]
method = "fixed"

[planner.decentral]
workers = 1
{extra}
[planner.nbs]
workers = 1
{extra}
"""


def unicycle_swap(n: int = 4, radius: float = 20.0, show_at: float = 3.0, extra: str = "") -> str:
    """n unicycles on a circle of radius 20 m swap antipodal points: all meet at the centre."""
    angles = np.arange(n) * 2 * np.pi / n
    starts = [[radius * np.cos(a), radius * np.sin(a), 100.0] for a in angles]
    ends = [starts[(i + n // 2) % n] for i in range(n)]
    return unicycle_header(f"swap{n}", 20, 8.0, 3) + f"""\
[agents]
count = {n}
start = {{ pattern = "points", positions = {_points(starts)} }}

[[show]]
at = {show_at}
formation = {{ pattern = "points", positions = {_points(ends)} }}

""" + _fixed_assignment_and_planners(extra)


def di_swap(extra: str = "", starts=None, ends=None, show_at: float = 3.0, duration: float = 12.0,
            box: tuple = ((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0))) -> str:
    """Double integrators (d_safe 0.35 m, downwash 2) flying from `starts` to `ends` in a box; by default 6
    on a hexagon (radius 1 m, alternating 0.2 m in height) swapping antipodal corners in a 4 m box."""
    if starts is None:
        angles = np.arange(6) * np.pi / 3
        starts = [[np.cos(a), np.sin(a), 1.5 + 0.1 * (-1) ** i] for i, a in enumerate(angles)]
        ends = [starts[(i + 3) % 6] for i in range(6)]
    return double_integrator_header(f"swap{len(starts)}", duration, box) + f"""\
[agents]
count = {len(starts)}
start = {{ pattern = "points", positions = {_points(starts)} }}

[[show]]
at = {show_at}
formation = {{ pattern = "points", positions = {_points(ends)} }}

""" + _fixed_assignment_and_planners(extra)


# ---------------------------------------------------------------- 1. the planes' argument, property test

def chord_distances(p_i: np.ndarray, p_j: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(H, len(DENSE)) ellipsoidal distances of two plans (H+1, 3) along their chords."""
    rel = (p_i - p_j) * scale
    r = (1 - DENSE)[None, :, None] * rel[:-1, None] + DENSE[None, :, None] * rel[1:, None]
    return np.linalg.norm(r, axis=2)


def random_plan(rng, start: np.ndarray, H: int, step: float, planar: bool) -> np.ndarray:
    """(H+1, 3) a random walk from `start` with steps of length <= `step`."""
    moves = rng.normal(size=(H, 3))
    if planar:
        moves[:, 2] = 0.0
    moves *= (step * rng.uniform(0, 1, (H, 1))) / np.maximum(np.linalg.norm(moves, axis=1, keepdims=True), 1e-12)
    if rng.random() < 0.3:  # sometimes a straight line, the common case of a plan
        moves[:] = moves[0]
    return start + np.concatenate([np.zeros((1, 3)), np.cumsum(moves, axis=0)])


def min_half_gap(p_i, p_j, scale) -> float:
    return float(planes(p_i, p_j[None], scale, ahead=np.array([True])).half_gap.min())


def separated(rng, p_i: np.ndarray, p_j: np.ndarray, scale: np.ndarray, required: float, planar: bool) -> np.ndarray:
    """p_j moved (rigidly, along a random direction) to where the committed plans keep a half-gap of at least
    `required`: mostly just at the boundary (the tight case), sometimes farther."""
    direction = rng.normal(size=3)
    if planar:
        direction[2] = 0.0
    direction /= np.linalg.norm(direction)
    p_j = p_j - p_j[0] + p_i[0] + 1e-3 * direction  # start next to drone i: infeasible
    lo, hi = 0.0, 2 * required
    while min_half_gap(p_i, p_j + hi * direction / scale, scale) < required:
        lo, hi = hi, 2 * hi
    for _ in range(60):  # bisection to the boundary, keeping the feasible end
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if min_half_gap(p_i, p_j + mid * direction / scale, scale) >= required else (mid, hi)
    extra = rng.choice([0.0, 0.0, rng.uniform(0, 0.1), rng.uniform(0, 3)]) * required
    farther = p_j + (hi + extra) * direction / scale
    # the half-gap is not monotone along a rigid shift (each |r(h) + t e| is convex in t, their minimum not)
    return farther if min_half_gap(p_i, farther, scale) >= required else p_j + hi * direction / scale


def candidate(rng, committed: np.ndarray, plane: Planes, lower: np.ndarray, scale: np.ndarray, size: float,
              planar: bool) -> np.ndarray:
    """A random plan (H+1, 3) from the committed plan's start that satisfies the rows of `plane` (P = 1):
    each sample moves from the committed one along a random direction, up to where it meets a plane
    (often exactly there: the tight case) or a random fraction of the way."""
    H = len(committed) - 1
    q = committed * scale
    noise = rng.normal(size=q.shape) * size
    if planar:
        noise[:, 2] = 0.0
    noise[0] = 0.0  # the first interval starts at the measured state
    out = q.copy()
    for s in range(1, H + 1):
        rows = [(plane.normal[0, s - 1], lower[0, s - 1, 1])]  # end of interval s - 1
        if s < H:
            rows.append((plane.normal[0, s], lower[0, s, 0]))  # start of interval s
        room = 1.0
        for n, lo in rows:
            slope = float(n @ noise[s])
            if slope < 0:
                room = min(room, (float(n @ q[s]) - lo) / -slope)
        fraction = rng.choice([1.0, 1.0, rng.uniform(0, 1)])
        out[s] = q[s] + max(room, 0.0) * fraction * noise[s]
    return out / scale


@st.composite
def plane_cases(draw):
    name = draw(st.sampled_from(["unicycle", "double_integrator"]))
    dt = draw(st.sampled_from([0.05, 0.1, 0.2]))
    if name == "unicycle":
        limits = {"v_max": draw(st.floats(2.0, 20.0)), "omega_max": draw(st.floats(0.2, 3.0)),
                  "n_max": draw(st.floats(1.05, 4.0))}
    else:
        limits = {"v_max": draw(st.floats(0.5, 5.0)), "a_max": draw(st.floats(0.2, 5.0))}
    return dict(name=name, dt=dt, limits=limits, c=draw(st.floats(0.5, 3.0)), d_safe=draw(st.floats(0.3, 6.0)),
                H=draw(st.integers(1, 20)), seed=draw(st.integers(0, 2**32 - 1)))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plane_cases())
def test_plans_on_their_sides_of_the_planes_stay_d_safe_apart_in_continuous_time(case):
    """Two drones' committed plans keep a half-gap >= d_safe / 2 + delta; any candidate plans that satisfy
    their own planes are >= d_safe + 2 delta apart along every chord (ellipsoidal metric), so motion that
    strays from the chords by <= delta keeps d_safe; the committed plans satisfy their own planes; the
    planes of (i, j) and (j, i) are exact negatives."""
    model = make_model(case["name"], case["dt"], case["limits"])
    rng = np.random.default_rng(case["seed"])
    planar, c, d_safe, H = model.planar, case["c"], case["d_safe"], case["H"]
    scale = scaling(c)
    delta = chord_deviation(model.accel_bound, case["dt"], c)
    required = d_safe / 2 + delta
    step = model.v_max * case["dt"]
    start = rng.uniform(-3 * d_safe, 3 * d_safe, 3)
    committed_i = random_plan(rng, start, H, step, planar)
    committed_j = random_plan(rng, start + rng.normal(size=3), H, step, planar)
    if planar:
        committed_j[:, 2] = committed_i[0, 2] + rng.choice([0.0, rng.uniform(-d_safe, d_safe)])
    committed_j = separated(rng, committed_i, committed_j, scale, required, planar)

    p_ij = planes(committed_i, committed_j[None], scale, ahead=np.array([True]))
    p_ji = planes(committed_j, committed_i[None], scale, ahead=np.array([False]))
    assert p_ij.half_gap.min() >= required
    np.testing.assert_array_equal(p_ji.normal, -p_ij.normal)
    np.testing.assert_array_equal(p_ji.mid, -p_ij.mid)  # n . m with the same mid-points m and n negated
    np.testing.assert_array_equal(p_ji.half_gap, p_ij.half_gap)
    np.testing.assert_allclose(np.linalg.norm(p_ij.normal, axis=2), 1.0)
    lower_i, lower_j = p_ij.lower(required), p_ji.lower(required)
    np.testing.assert_array_equal(lower_i, p_ij.mid + required)  # b = required: the committed gap suffices

    # recursive feasibility, geometrically: the committed plans keep their own planes
    assert clearance(p_ij.normal, committed_i, lower_i, scale)[0] >= -1e-9
    assert clearance(p_ji.normal, committed_j, lower_j, scale)[0] >= -1e-9

    size = rng.choice([0.3, 1.0, 3.0]) * d_safe
    for _ in range(5):
        cand_i = candidate(rng, committed_i, p_ij, lower_i, scale, size, planar)
        cand_j = candidate(rng, committed_j, p_ji, lower_j, scale, size, planar)
        assert clearance(p_ij.normal, cand_i, lower_i, scale)[0] >= -1e-9
        assert clearance(p_ji.normal, cand_j, lower_j, scale)[0] >= -1e-9
        chord = chord_distances(cand_i, cand_j, scale)
        assert chord.min() >= d_safe + 2 * delta - 1e-9, (chord.min(), d_safe + 2 * delta)
        # the true motion is each chord plus a deviation of (scaled) norm <= delta: >= d_safe even with both
        # deviations toward each other (chord - 2 delta, above); and with random ones
        rel = ((1 - DENSE)[None, :, None] * (cand_i - cand_j)[:-1, None]
               + DENSE[None, :, None] * (cand_i - cand_j)[1:, None])
        for _ in range(3):
            dev = rng.normal(size=(2,) + rel.shape)
            dev *= delta * rng.uniform(0, 1, dev.shape[:-1] + (1,)) / np.linalg.norm(dev * scale, axis=-1,
                                                                                       keepdims=True)
            moved = np.linalg.norm((rel + dev[0] - dev[1]) * scale, axis=2)
            assert moved.min() >= d_safe - 1e-9


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(["unicycle", "double_integrator"]), dt=st.sampled_from([0.05, 0.1, 0.2]),
       c=st.floats(0.5, 3.0), seed=st.integers(0, 2**32 - 1))
def test_motion_strays_from_its_chord_by_at_most_delta(name, dt, c, seed):
    """delta = chord_deviation(accel_bound, dt, c) bounds the exact motion's distance from the chord
    between its samples (scaled coordinates), for any state and inputs within the limits."""
    rng = np.random.default_rng(seed)
    if name == "unicycle":
        limits = {"v_max": rng.uniform(2, 20), "omega_max": rng.uniform(0.2, 3), "n_max": rng.uniform(1.05, 4)}
    else:
        limits = {"v_max": rng.uniform(0.5, 5), "a_max": rng.uniform(0.2, 5)}
    model = make_model(name, dt, limits)
    delta = chord_deviation(model.accel_bound, dt, c)
    scale = scaling(c)
    lb, ub = model.u_bounds
    within = [make_model(name, dt * s, limits) for s in DENSE[1:]]  # exact: the same motion, stopped at s dt
    worst = 0.0
    for _ in range(10):
        u = rng.uniform(lb, ub)
        if name == "unicycle":
            u = model.project_inputs(u[None])[0]
            if rng.random() < 0.5:  # the extreme turn
                u[0] = limits["v_max"]
                u[1] = min(limits["omega_max"], model.lateral_accel_max / u[0]) * rng.choice([-1, 1])
            x = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi)])
        else:
            x = np.concatenate([rng.uniform(-10, 10, 3), rng.uniform(-1, 1, 3) * limits["v_max"]])
            if rng.random() < 0.5:
                u = np.sign(rng.normal(size=3)) * limits["a_max"]
        path = [model.positions(part.step(x, u), 100.0)[0] for part in within]
        path = np.vstack([model.positions(x[None], 100.0), path])
        chord = (1 - DENSE)[:, None] * path[0] + DENSE[:, None] * path[-1]
        worst = max(worst, float(np.linalg.norm((path - chord) * scale, axis=1).max()))
    assert worst <= delta * (1 + 1e-9) + 1e-12


def head_on(scale):
    """Two plans flying head-on along x at one altitude that meet at their middle sample (|r*| = 0)."""
    a = np.linspace([-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], 5)
    b = a[:, [0, 1, 2]] * [-1.0, 1.0, 1.0]
    return a, b, planes(a, b[None], scale, ahead=np.array([True])), planes(b, a[None], scale, ahead=np.array([False]))


def test_plans_that_meet_still_pick_opposite_sides():
    """|r*| = 0: the tie-break gives the two drones opposite normals and b = 0."""
    a, b, p_ab, p_ba = head_on(scaling(2.0))
    assert p_ab.half_gap[0, 1] == p_ab.half_gap[0, 2] == 0.0
    np.testing.assert_array_equal(p_ab.normal, -p_ba.normal)
    np.testing.assert_array_equal(p_ab.half_gap, p_ba.half_gap)


def test_plans_that_meet_satisfy_their_own_planes():
    """The module's recursive-feasibility claim, in the degenerate case: the committed plans satisfy their
    own planes (with b = min(required, |r*| / 2) = 0 where they meet)."""
    scale = scaling(2.0)
    a, b, p_ab, p_ba = head_on(scale)
    assert clearance(p_ab.normal, a, p_ab.lower(2.0), scale)[0] >= -1e-12
    assert clearance(p_ba.normal, b, p_ba.lower(2.0), scale)[0] >= -1e-12


# ---------------------------------------------------------------- 2. recorded runs: the committed plan is feasible

class Recording:
    """An executor that keeps every LocalProblem it solved (the real executor solves them)."""

    def __init__(self, inner):
        self.inner, self.problems = inner, []

    def solve(self, problems):
        self.problems.extend(problems)
        return self.inner.solve(problems)

    def close(self):
        self.inner.close()


class Checked:
    """A planner (nbs or decentral, collision = "hard") whose every step is checked: the committed plan of
    every drone is the previous plan shifted and ended at rest, it is feasible for every local problem the
    solver got (plane rows with the problem's lower bounds, terminal rows, rate limits, the whole NLP), and
    with `pairwise` the accepted plans keep d_safe + 2 delta to each other along their chords."""

    def __init__(self, inner, pairwise: bool = True, fault=None):
        self.inner, self.name, self.pairwise, self.fault = inner, inner.name, pairwise, fault
        self.steps = []  # per step: (problems, smallest plane clearance of the accepted plans (m))

    def reset(self, sc, reference, rng):
        self.inner.reset(sc, reference, rng)
        self.fleet = fleet = self.inner.fleet
        fleet.executor = self.recording = Recording(fleet.executor)
        if self.fault is not None:
            self.fault(fleet)
        self.form = formulate(fleet.model, fleet.shape)
        self.g = ca.Function("g", [self.form.w, self.form.p], [self.form.g])
        self.previous = None

    def step(self, k, x, u_prev):
        self.recording.problems = []
        u, info = self.inner.step(k, x, u_prev)
        self.check(k, x, u_prev, u)
        return u, info

    def close(self):
        self.inner.close()

    def rollout(self, x0, inputs):
        model, states = self.fleet.model, [np.asarray(x0, float)]
        for v in inputs:
            states.append(model.step(states[-1], v)[0])
        return np.vstack(states)

    def check(self, k, x, u_prev, u):
        fleet, model, H = self.fleet, self.fleet.model, self.fleet.H
        c_inputs, c_positions, c_states = fleet.plans.committed
        rest = model.rest_inputs(1)[0]
        assert np.array_equal(c_inputs[:, -1], np.tile(rest, (fleet.n, 1)))
        if self.previous is not None:  # the previous plan, shifted one step, flown from the measured state
            old_inputs, old_positions = self.previous
            np.testing.assert_array_equal(c_inputs[:, :-1], old_inputs[:, 1:])
            np.testing.assert_allclose(c_positions[:, :-1], old_positions[:, 1:], atol=1e-9)
        problems = self.recording.problems
        assert {p.agent for p in problems} == set(range(fleet.n))
        for prob in problems:
            i = prob.agent
            np.testing.assert_array_equal(prob.x0, x[i])
            np.testing.assert_array_equal(prob.u_prev, u_prev[i])
            np.testing.assert_array_equal(prob.committed[1], c_inputs[i])
            np.testing.assert_array_equal(prob.committed[0], c_states[i])
            states = self.rollout(x[i], c_inputs[i])
            np.testing.assert_allclose(model.positions(states, fleet.altitude[i]), c_positions[i], atol=1e-9)
            # the planes the problem holds are those of the committed plans (as the radio delivered them)
            ids, plane, required = fleet.step_planes.of(i)
            seen = c_positions[ids] if fleet.links is None else fleet.links.seen(i, ids, c_positions)
            again = planes(c_positions[i], seen, fleet.scale, ahead=ids > i)
            np.testing.assert_allclose(prob.plane_normal[: len(ids)], again.normal, atol=1e-12)
            np.testing.assert_allclose(prob.plane_lower[: len(ids)], again.lower(required + fleet.buffer), atol=1e-9)
            # plane rows with the lower bounds the OCP got
            assert clearance(prob.plane_normal, c_positions[i], prob.plane_lower, fleet.scale).min() >= -1e-9, (k, i)
            # terminal rows: the committed plan ends at rest
            if model.name == "unicycle":
                assert c_inputs[i, -1, 0] == 0.0
            else:
                assert np.abs(states[-1, 3:6]).max() <= 1e-6, (k, i, states[-1])
            # input box and rate limits w.r.t. the input applied in the previous step (GN-SQP's QP keeps the
            # bounds to about 1e-6: FEASIBILITY_TOL)
            lb, ub = model.u_bounds
            assert np.all(c_inputs[i] >= lb - 1e-6) and np.all(c_inputs[i] <= ub + 1e-6), (k, i)
            rate = np.abs(np.diff(np.vstack([u_prev[i], c_inputs[i]]), axis=0))
            assert np.all(rate <= model.du_max + 1e-6), (k, i, rate.max(axis=0))
            # and the whole NLP: every row of g and every bound, at the committed plan
            w = np.concatenate([states.ravel(), c_inputs[i].ravel()])
            g = np.asarray(self.g(w, self.form.params.pack(prob))).ravel()
            assert np.all(g >= self.form.lbg - 1e-6) and np.all(g <= self.form.ubg + 1e-6), (
                k, i, np.flatnonzero((g < self.form.lbg - 1e-6) | (g > self.form.ubg + 1e-6)))
            assert np.all(w >= self.form.lbw - 1e-6) and np.all(w <= self.form.ubw + 1e-6)
        # the applied inputs are the accepted plans' first inputs
        np.testing.assert_array_equal(u, fleet.plans.inputs[:, 0])
        tightest = np.inf
        if self.pairwise:  # every pair, in reach or not: the accepted plans on their sides of the planes
            plans = fleet.plans.positions
            for i in range(fleet.n):
                for j in range(i + 1, fleet.n):
                    pair = planes(c_positions[i], c_positions[j][None], fleet.scale, ahead=np.array([True]))
                    b = min(fleet.required, float(pair.half_gap.min()))
                    gap = chord_distances(plans[i], plans[j], fleet.scale).min()
                    assert gap >= 2 * b - 2 * TOLERANCE_M - 1e-9, (k, i, j, gap, 2 * b)
                    tightest = min(tightest, gap - 2 * fleet.required)
        self.steps.append((problems, tightest))
        self.previous = fleet.plans.inputs.copy(), fleet.plans.positions.copy()


@pytest.mark.parametrize("model,planner,steps", [
    ("unicycle", "decentral", 60), ("double_integrator", "decentral", 40), ("unicycle", "nbs", 40),
])
def test_committed_plans_stay_feasible_on_a_recorded_run(tmp_path, model, planner, steps):
    text = unicycle_swap() if model == "unicycle" else di_swap()
    sc = scenario.load(write(tmp_path, text))
    checked = Checked(make_planner(planner))
    result = simulate(sc, checked, progress=False, n_steps=steps)
    assert len(checked.steps) == steps
    infos = result.infos
    # calm air, no faults: the committed plans never come too close, nothing is relaxed
    assert sum(i.infeasible for i in infos) == 0 and max(i.slack_m for i in infos) == 0.0
    # the pairwise check bit: some accepted pair came within d_safe / 4 of the gap its planes promise
    assert min(t for _, t in checked.steps) < 0.25 * sc.d_safe
    values, report = rundir.write(result, tmp_path / "run")
    assert report.ok, [v.describe() for v in report.violations]
    assert report.min_separation_m >= sc.d_safe and report.min_separation_m < 2 * sc.d_safe
    assert check_run(tmp_path / "run").ok
    assert values["infeasible_steps"] == 0 and values["slack_max_m"] == 0.0
    assert values["unsafe_plans_rejected"] == sum(i.rejected for i in infos)
    # they made progress (the swap is under way, not a standstill at the start)
    moved = np.linalg.norm(result.positions[-1] - result.positions[0], axis=1)
    assert moved.min() > sc.d_safe


# ---------------------------------------------------------------- 3. withheld plans

class WithheldLosses:
    """The radio's random stream with chosen links forced to lose every message in a window of steps: the
    receivers keep an old plan of those senders (Links shifts it by its age)."""

    def __init__(self, rng, links: list[tuple[int, int]], steps: range):
        self.rng, self.links, self.steps, self.k = rng, links, steps, -1

    def random(self, shape):
        draw = self.rng.random(shape)
        self.k += 1
        if self.k in self.steps:
            for receiver, sender in self.links:
                draw[receiver, sender] = 0.0  # < comm_loss: lost
        return draw


def test_withheld_plans_keep_the_run_safe(tmp_path):
    """Drones 0 and 1 (neighbours on the circle) hear nothing from each other for 16 steps while all four
    converge on the centre, on top of 30 % random message loss."""
    text = unicycle_swap() + "\n[faults]\ncomm_loss = 0.3\n"
    sc = scenario.load(write(tmp_path, text))

    def withhold(fleet):
        fleet.links.rng = WithheldLosses(fleet.links.rng, [(0, 1), (1, 0)], range(5, 21))

    checked = Checked(make_planner("decentral"), pairwise=False, fault=withhold)
    result = simulate(sc, checked, progress=False, n_steps=60)
    ages = [i.info_age for i in result.infos]
    assert max(a[1] for a in ages) >= 16  # the withheld link's age reached the window's length
    assert checked.fleet.links.log[20][1] >= 16
    out = tmp_path / "run"
    rundir.write(result, out)
    report = check_run(out)
    assert report.n_collision_pairs == 0 and report.ok, [v.describe() for v in report.violations]
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("infeasible_steps", "slack_max_m", "unsafe_plans_rejected"):
        assert key in metrics
    assert metrics["info_age_max_steps"] >= 16
    assert metrics["infeasible_steps"] == sum(i.infeasible for i in result.infos)
    assert metrics["slack_max_m"] == max(i.slack_m for i in result.infos)


def test_comm_loss_run_through_the_cli_is_safe(tmp_path):
    text = unicycle_swap() + "\n[faults]\ncomm_loss = 0.3\n"
    out = tmp_path / "run"
    assert main(["run", str(write(tmp_path, text)), "--planner", "decentral", "--out", str(out),
                 "--steps", "50"]) in (0, 1)
    report = check_run(out)
    assert report.n_collision_pairs == 0 and report.ok
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"infeasible_steps", "slack_max_m", "unsafe_plans_rejected"} <= set(metrics)
    assert metrics["messages_lost_pct"] > 10 and metrics["info_age_max_steps"] >= 2


# ---------------------------------------------------------------- 4. the penalty ablation

@pytest.mark.parametrize("name,M,terminal,axes", [("unicycle", 3, 1, 2), ("double_integrator", 2, 3, 3)])
def test_penalty_shape_has_no_plane_terminal_or_box_rows(name, M, terminal, axes):
    model = make_model(name, 0.1, {})
    H = 8
    shape = OCPShape(H, M, 0, 1.0, (0.1,) * model.nu, 5.0, 2.0, 0.2, 60.0, (-50.0,) * 3, (50.0,) * 3, hard=False)
    Mp = M + 2  # the plane rows have their own neighbour slots
    soft, hard = formulate(model, shape), formulate(model, dataclasses.replace(shape, hard=True, plane_slots=Mp))
    assert len(hard.lbg) - len(soft.lbg) == Mp * (2 * H - 1) + terminal + 2 * axes * H  # box: both sides, h = 1..H
    # plane_n, plane_lo, box_lo, box_hi are the last slices of p: only the hard rows depend on them
    assert soft.params.sizes["plane_n"] + soft.params.sizes["plane_lo"] == 0
    planes = hard.params.vector[-5 * H * Mp - 6:-6]
    assert ca.depends_on(hard.g, planes) and not ca.depends_on(soft.g, soft.params.vector[-6:])
    assert ca.jacobian(hard.g, planes).nnz() == Mp * (2 * H - 1) * 4
    on_planes = [i for i in range(hard.g.shape[0]) if ca.depends_on(hard.g[i], planes)]
    assert hard.plane_rows.tolist() == on_planes  # the rows GN-SQP sets apart are exactly the plane rows
    assert ca.jacobian(hard.g, hard.params.vector[-6:]).nnz() == 2 * axes * H
    assert list(hard.params.sizes)[-4:] == ["plane_n", "plane_lo", "box_lo", "box_hi"]


class Spy:
    """Keeps the fleet of a planner (simulate closes it) and the problems its solver got."""

    def __init__(self, inner):
        self.inner, self.name, self.committed = inner, inner.name, []

    def reset(self, *args):
        self.inner.reset(*args)
        self.fleet = self.inner.fleet
        self.fleet.executor = self.recording = Recording(self.fleet.executor)

    def step(self, k, x, u):
        out = self.inner.step(k, x, u)
        self.committed.append(self.fleet.plans.committed)
        return out

    def close(self):
        self.inner.close()


# 30 steps of decentral on unicycle_swap() by the code before the hard constraints (commit 661c3f4, collision
# rule then implicit), final states (x, y, heading); the penalty rule reproduced them bit for bit.
BEFORE_HARD_CONSTRAINTS = np.array([
    [12.197097240720721, 0.00012457007638935874, 3.141381714293087],
    [-0.00012457007638974442, 12.197097240720721, -1.5710072660915995],
    [-12.197097240720721, -0.00012457007638580166, -0.0002109392966992795],
    [0.00012457007638655624, -12.197097240720721, 1.5705853874981968],
])


def test_penalty_run_is_the_old_extrapolated_shift_and_deterministic(tmp_path):
    sc = scenario.load(write(tmp_path, unicycle_swap(extra='collision = "penalty"')))
    runs = []
    for _ in range(2):
        spy = Spy(make_planner("decentral"))
        runs.append(simulate(sc, spy, progress=False, n_steps=30))
        assert not spy.fleet.hard and not spy.fleet.shape.hard and not spy.fleet.plans.at_rest
        assert all(c is None for c in spy.committed)
        assert all(p.plane_normal is None and p.plane_lower is None and p.committed is None
                   for p in spy.recording.problems)
        assert sum(i.infeasible + i.rejected for i in runs[-1].infos) == 0
    np.testing.assert_array_equal(runs[0].states, runs[1].states)
    np.testing.assert_array_equal(runs[0].inputs, runs[1].inputs)
    np.testing.assert_allclose(runs[0].states[-1], BEFORE_HARD_CONSTRAINTS, atol=1e-6)
    # the hard rule plans differently (plans end at rest), so the comparison above can tell them apart
    hard = simulate(scenario.load(write(tmp_path, unicycle_swap(), "hard.toml")), make_planner("decentral"),
                    progress=False, n_steps=30)
    assert np.abs(hard.states[-1] - BEFORE_HARD_CONSTRAINTS).max() > 1e-3


# ---------------------------------------------------------------- 5. bad input

V_MIN = "omega_max = 1.0\nv_min = 1.0"


@pytest.mark.parametrize("planner", ["decentral", "nbs"])
@pytest.mark.parametrize("extra", ['collision = "hard"', ""])
def test_hard_collision_with_a_unicycle_that_cannot_stop_is_rejected(tmp_path, capsys, planner, extra):
    path = write(tmp_path, unicycle_swap(extra=extra).replace("omega_max = 1.0", V_MIN))
    out = tmp_path / "out"
    assert main(["run", str(path), "--planner", planner, "--out", str(out), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"nbsdmpc: error: {path}") and "v_min" in err and "Traceback" not in err, err
    assert not out.exists()


def test_penalty_collision_accepts_a_unicycle_that_cannot_stop(tmp_path):
    path = write(tmp_path, unicycle_swap(extra='collision = "penalty"').replace("omega_max = 1.0", V_MIN))
    out = tmp_path / "out"
    assert main(["run", str(path), "--planner", "decentral", "--out", str(out), "--steps", "2"]) != 2
    assert (out / "trajectory.csv").exists()


@pytest.mark.parametrize("planner", ["decentral", "nbs"])
def test_unknown_collision_rule_is_rejected(tmp_path, capsys, planner):
    path = write(tmp_path, unicycle_swap(extra='collision = "soft"'))
    out = tmp_path / "out"
    assert main(["run", str(path), "--planner", planner, "--out", str(out), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    # every planner table is checked at load: the first with the bad value is named, whichever planner runs
    assert ".collision" in err and '"soft"' in err and "hard, penalty" in err, err
    assert not out.exists()


# ---------------------------------------------------------------- the safety guard of Fleet.accept

def test_accept_rejects_a_plan_that_crosses_a_plane_and_flies_the_committed_plan(tmp_path):
    from nbsdmpc.planners.fleet import Fleet, LocalSettings
    from nbsdmpc.problem import reference

    sc = scenario.load(write(tmp_path, unicycle_swap(n=2, radius=6.0)))
    fleet = Fleet(sc, reference.build(sc), LocalSettings(workers=1))
    try:
        model = fleet.model
        x = model.initial_states(sc.starts, sc.starts[::-1])  # facing each other, 12 m apart, at rest
        fleet.begin_step(0, x)
        committed_inputs, committed_positions, _ = fleet.plans.committed
        good = np.zeros((fleet.H, 2))  # staying put is safe
        bad = np.zeros((fleet.H, 2))
        bad[:, 0] = np.minimum(2.0 * np.arange(1, fleet.H + 1), 10.0)  # full speed ahead, into the other
        bad[-3:, 0] = [4.0, 2.0, 0.0]
        solutions = []
        for i, inputs in enumerate((bad, good)):
            states = [x[i]]
            for v in inputs:
                states.append(model.step(states[-1], v)[0])
            positions = model.positions(np.vstack(states), fleet.altitude[i])
            solutions.append(LocalSolution(i, True, "crafted", np.vstack(states), inputs, positions, 0.0, 0.0, 0.0,
                                           0.0, 1))
        assert list(fleet.safe([0, 1], np.array([s.positions for s in solutions]))) == [False, True]
        applied, failures, rejected = fleet.accept(x, solutions)
        assert rejected == 1 and failures == 1
        np.testing.assert_array_equal(fleet.plans.inputs[0], committed_inputs[0])
        np.testing.assert_array_equal(fleet.plans.positions[0], committed_positions[0])
        np.testing.assert_array_equal(applied[0], committed_inputs[0, 0])
        np.testing.assert_array_equal(fleet.plans.inputs[1], good)
    finally:
        fleet.close()


# ---------------------------------------------------------------- plane neighbours and the reference cap

def test_plane_neighbors_below_max_neighbors_is_rejected(tmp_path, capsys):
    path = write(tmp_path, unicycle_swap(extra="max_neighbors = 8\nplane_neighbors = 4"))
    out = tmp_path / "out"
    assert main(["run", str(path), "--planner", "nbs", "--out", str(out), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ".plane_neighbors" in err and ">= max_neighbors" in err, err
    assert not out.exists()


def test_planes_reach_more_drones_than_the_penalty_and_the_guard_rarely_refuses(tmp_path):
    """In a dense 3-D swap (27 double integrators in a 2.4 m cube) a drone's plan can cross the plane of a
    drone outside its M = 4 penalty neighbours: the plane rows go to the plane_neighbors closest, so the
    solutions are flown, not refused by the guard (with planes only to the M, most were)."""
    grid = np.stack(np.meshgrid(*[np.linspace(-1.2, 1.2, 3)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    starts = (grid + [0.0, 0.0, 2.0]).tolist()
    text = di_swap("margin = 0.5\nmax_neighbors = 4", starts, starts[::-1], show_at=0.0, duration=6.0,
                   box=((-3.0, -3.0, 0.0), (3.0, 3.0, 5.0)))
    sc = scenario.load(write(tmp_path, text))
    runs = {}
    for planes_to in (4, 24):
        planner = make_planner("decentral", workers=1, plane_neighbors=planes_to)
        result = simulate(sc, planner, progress=False)
        rundir.write(result, tmp_path / f"run{planes_to}")
        assert check_run(tmp_path / f"run{planes_to}").n_collision_pairs == 0
        runs[planes_to] = sum(info.rejected for info in result.infos)
    assert runs[24] < runs[4] / 4, runs


def test_within_reach_caps_the_pull_of_a_reference_that_ran_ahead():
    from nbsdmpc.planners.fleet import within_reach

    here = np.array([[0.0, 0.0, 10.0], [5.0, 0.0, 10.0]])
    refs = np.array([[[30.0, 40.0, 10.0], [6.0, 0.0, 10.0]]] * 3)  # (H, N, 3): 50 m and 1 m ahead
    capped = within_reach(refs, here, reach=20.0)
    np.testing.assert_allclose(capped[:, 0], [[12.0, 16.0, 10.0]] * 3)  # on the way, 20 m out
    np.testing.assert_array_equal(capped[:, 1], refs[:, 1])  # within reach: untouched


def test_central_under_the_plane_rule_is_safe_where_all_drones_meet(tmp_path):
    """The centralized MPC flies the same rule (joint planes of the committed plans, plans end at rest):
    four unicycles swapping antipodal points through one centre stay d_safe apart in continuous time, and
    its committed plans never came closer than d_safe (no slack)."""
    text = unicycle_swap(n=4, show_at=2.0).replace("duration = 8.0", "duration = 14.0")
    sc = scenario.load(write(tmp_path, text))
    result = simulate(sc, make_planner("central"), progress=False)
    values, _ = rundir.write(result, tmp_path / "run")
    report = check_run(tmp_path / "run")
    assert report.ok and report.min_separation_m >= sc.d_safe, report.min_separation_m
    assert values["infeasible_steps"] == 0 and values["solver_failures"] == 0
    final = np.linalg.norm(result.positions[-1] - result.references[-1], axis=1)
    assert np.all(final < 1.0), final  # and they get through (later than under the distance rule: 12 s vs 8 s)


def test_central_distance_rule_is_the_ablation(tmp_path, capsys):
    path = write(tmp_path, unicycle_swap() + '[planner.central]\ncollision = "soft"\n')
    out = tmp_path / "out"
    assert main(["run", str(path), "--planner", "central", "--out", str(out), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "planner.central.collision" in err and "hard, distance" in err, err


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_plans_on_their_side_of_an_obstacle_plane_keep_clear_of_it_between_samples(shape):
    """Obstacle planes: a plan whose every interval keeps both ends on its side of the plane to a (moving)
    obstacle stays min(R + delta, |r*|) from its centre all along the chords (the relative chord is linear),
    in the obstacle's metric (horizontal for a vertical cylinder); the committed plan satisfies its planes."""
    rng = np.random.default_rng(7)
    H, R, keep = 6, 1.0, 1.2
    metric = np.array([[[1.0, 1.0, 0.0 if shape == "cylinder" else 1.0]]])
    checked = 0
    for _ in range(300):
        own = np.cumsum(rng.normal(0.0, 0.6, (1, H + 1, 3)), axis=1) + rng.uniform(-3, 3, 3)
        track = rng.uniform(-1, 1, 3) + np.outer(np.arange(H + 1), rng.normal(0.0, 0.3, 3))[None]
        plane = obstacle_planes(own, track, metric)
        lower = plane.lower(keep)
        assert clearance(plane.normal * metric, own, lower, np.ones(3))[0] >= -1e-9  # the committed plan
        plan = own + rng.normal(0.0, 0.8, own.shape)
        plan[:, 0] = own[:, 0]
        ends = np.einsum("phk,phk->ph", plane.normal, (metric * plan)[:, 1:]) - lower[..., 1]
        starts = np.einsum("phk,phk->ph", plane.normal, (metric * plan)[:, :-1]) - lower[..., 0]
        b = np.minimum(keep, plane.half_gap)[0]
        for h in np.flatnonzero((ends[0] >= 0) & (starts[0] >= 0)):
            s_ = DENSE[:, None]
            rel = (1 - s_) * (plan[0, h] - track[0, h]) + s_ * (plan[0, h + 1] - track[0, h + 1])
            assert np.linalg.norm(metric[0] * rel, axis=1).min() >= b[h] - 1e-9
            checked += 1
    assert checked > 200


def test_central_plans_dropped_drones_as_the_braking_they_fly(tmp_path):
    from nbsdmpc.problem.faults import braking

    text = unicycle_swap(n=4, show_at=2.0) + "[faults]\ndropout = [{ agent = 1, at = 0.3 }]\n"
    sc = scenario.load(write(tmp_path, text))
    planner = make_planner("central")
    result = simulate(sc, planner, progress=False, n_steps=6)
    model = sc.make_model()
    for k in (3, 5):  # after the dropout: the plan of drone 1 is its braking from the measured state
        x, u = result.states[k], result.inputs[k - 1]
        states, _ = braking(model, x[1], u[1], sc.horizon)
        expected = model.positions(states[:, 0], np.full(sc.horizon + 1, sc.starts[1, 2]))
        np.testing.assert_allclose(result.infos[k].predictions[1], expected, atol=1e-6)


def test_the_workspace_holds_between_samples_and_a_drone_at_its_edge_keeps_a_feasible_plan(tmp_path):
    """Goals on the workspace's face: the soft box lets the drone overshoot it (5.4 mm, measured); the hard
    box rows keep every sample delta inside, so the flight between samples stays in. A drone starting
    closer to the face than delta keeps its committed plan feasible (its box is widened to it)."""
    text = TINY_DI.replace("count = 4", "count = 2").replace(
        'start = { pattern = "random", separation = 0.75 }',
        'start = { pattern = "points", positions = [[-1.5, 0.0, 1.0], [1.999, 1.5, 1.0]] }').replace(
        'formation = { pattern = "random", separation = 0.75 }',
        'formation = { pattern = "points", positions = [[2.0, 0.0, 1.0], [-2.0, 1.5, 1.0]] }')  # both x faces
    sc = scenario.load(write(tmp_path, text))
    outside = {}
    for collision in ("hard", "penalty"):
        result = simulate(sc, make_planner("decentral", workers=1, collision=collision), progress=False)
        metrics, report = rundir.write(result, tmp_path / collision)
        outside[collision] = [v for v in report.violations if v.kind == "workspace"]
        if collision == "hard":
            assert metrics["solver_failures"] == 0 and metrics["failed_local_solves"] == 0
            x_end = result.states[-1, :, 0]
            assert x_end.max() > 1.99 and x_end.min() < -1.99  # both faces are reached to within delta
    assert outside["penalty"] and not outside["hard"]


# ---------------------------------------------------------------- the bookkeeping made fast: same answers

def test_ranked_neighbours_are_the_closest_predicted_paths_within_d_com(tmp_path):
    """Fleet.ranked (all pairs at once) against its definition, drone by drone: the drones within d_com,
    closest predicted path first, ties to the lower index."""
    from nbsdmpc.planners.fleet import Fleet, LocalSettings
    from nbsdmpc.problem import reference

    sc = scenario.load(write(tmp_path, unicycle_swap(n=12, radius=20.0)))
    fleet = Fleet(sc, reference.build(sc), LocalSettings(workers=1))
    try:
        rng = np.random.default_rng(3)
        predictions = rng.uniform(-60, 60, (fleet.n, fleet.H + 1, 3))  # some pairs beyond d_com = 60 m
        predictions[3] = predictions[5]  # a tie
        now = predictions[:, 0]
        for count in (2, 4, fleet.n):
            got = fleet.ranked(now, predictions, count)
            for i in range(fleet.n):
                near = [j for j in range(fleet.n) if j != i and np.linalg.norm(now[j] - now[i]) <= fleet.settings.d_com]
                gap = {j: np.linalg.norm((predictions[j] - predictions[i]) * fleet.scale, axis=1).min() for j in near}
                want = sorted(near, key=lambda j: (gap[j], j))[:count]
                assert list(got[i]) == want, (i, count)
    finally:
        fleet.close()


def test_plane_rows_are_reused_only_for_the_same_planes_and_start():
    """PlaneRows keeps each agent's selected rows for a repeat of the same problem (the bargaining's solves
    in one control step), and selects them anew when the planes or the start differ, or the caller changes
    its arrays in place afterwards."""
    from dataclasses import replace

    from nbsdmpc.ocp.gn_sqp import PlaneRows
    from tests.test_gn_sqp import problem, unicycle_shape

    model = make_model("unicycle", 0.1, {})
    shape = unicycle_shape()
    H, Mp = shape.horizon, 2
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(Mp, H, 3))
    normal /= np.linalg.norm(normal, axis=2, keepdims=True)
    lower = rng.uniform(-30, -5, (Mp, H, 2))
    prob = replace(problem(model, shape, [0.0, 0.0, 0.0], np.zeros((H, 3)), []), plane_normal=normal, plane_lower=lower)

    def fresh(p):
        rows = PlaneRows(model, H, Mp, 1.0, 0.5)
        rows.set(p)
        return rows.G, rows.lower

    rows = PlaneRows(model, H, Mp, 1.0, 0.5)
    rows.set(prob)
    first = rows.G
    rows.set(replace(prob, plane_normal=normal.copy(), plane_lower=lower.copy()))
    assert rows.G is first  # same content: reused
    for other in (replace(prob, plane_lower=lower + 20.0), replace(prob, x0=np.array([3.0, 0.0, 0.0]))):
        rows.set(other)
        G, low = fresh(other)
        np.testing.assert_array_equal(rows.G, G)
        np.testing.assert_array_equal(rows.lower, low)
    lower += 20.0  # in place, after the first problem was seen
    rows.set(prob)
    np.testing.assert_array_equal(rows.G, fresh(prob)[0])


def test_central_warm_duals_fly_the_same_plans_in_fewer_iterations(tmp_path):
    """`warm_duals` starts Ipopt from the last solve's multipliers as well: on the four-drone swap through one
    centre the flown trajectory is the one of the primal warm start (to the solver's tolerance), reached in
    fewer Ipopt iterations."""
    text = unicycle_swap(n=4, show_at=2.0).replace("duration = 8.0", "duration = 14.0")
    sc = scenario.load(write(tmp_path, text))
    runs, iterations = {}, {}
    for warm in (False, True):
        planner, counts = make_planner("central", warm_duals=warm), []
        solve = planner.step

        def counted(k, states, u_prev, solve=solve, planner=planner, counts=counts):
            out = solve(k, states, u_prev)
            counts.append(planner.nlp["solver"].stats()["iter_count"])
            return out
        planner.step = counted
        runs[warm], iterations[warm] = simulate(sc, planner, progress=False), sum(counts)
    assert np.max(np.abs(runs[True].positions - runs[False].positions)) < 2e-3  # measured 3.4e-4 m
    assert iterations[True] < 0.9 * iterations[False], iterations  # measured 1046 against 1312


def test_central_pair_penalty_keeps_the_local_mpc_comfort_zone(tmp_path):
    """`pair_penalty` adds the local MPC's pair penalty (below d_safe (1 + penalty_margin)) for every pair:
    the centralized optimum of the same costs as NBS-DMPC's, sum_i Jhat_i. Four unicycles swapping through
    one centre then keep farther apart (5.43 m when written) than without it, where they pass at the hard
    rows' d_safe (5.03 m)."""
    text = unicycle_swap(n=4, show_at=2.0).replace("duration = 8.0", "duration = 14.0")
    sc = scenario.load(write(tmp_path, text))
    closest = {}
    for penalty in (False, True):
        result = simulate(sc, make_planner("central", pair_penalty=penalty), progress=False)
        values, _ = rundir.write(result, tmp_path / f"run{penalty}")
        report = check_run(tmp_path / f"run{penalty}")
        assert report.ok and values["solver_failures"] == 0
        closest[penalty] = report.min_separation_m
    assert closest[False] < 1.02 * sc.d_safe < 1.05 * sc.d_safe < closest[True], closest
