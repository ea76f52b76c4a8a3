"""NBS-DMPC (seed 003, DESIGN section 3): Nash bargaining over the drones' local MPC plans.

Per control step k:
  1. Disagreement point. Every drone solves its local NLP alone against its neighbours' shifted
     previous plans (decentralized MPC); d_i = Jhat_i = J_i + P_i / sigma of that non-cooperative joint
     profile, evaluated with every drone's decentralized plan.
  2. Bargaining, p = 1..P_max, by one of two rules (`bargaining`):
     nash (default): toward the Nash bargaining solution of the neighbourhood game,
                    max sum_j log(d_j - Jhat_j) over the joint plan, Jhat_j = J_j + P_j / sigma with the
                    game's fixed sigma. Drone i's plan enters its own Jhat_i and, through the pair
                    penalties phi_ij = phi_ji, its neighbours' Jhat_j; so the optimality condition in
                    drone i's plan, multiplied by its gain g_i = d_i - Jhat_i, is that of minimizing
                        J_i + (1/sigma) [P_i + sum_{j in N_i} (g_i / g_j) phi_ij]
                    (the weighted-sum form of the NBS, Nash 1950 / Harsanyi): every pair penalty
                    weighted 1 + g_i / g_j. Each iteration every drone minimizes that with the gains of
                    the last joint profile (floored at gain_floor max(|d|, 1), ratios capped at
                    `weight_cap`; at p = 1 all gains are 0, so the weights are 2: the fleet's sum).
                    A drone that gained more than its neighbour yields more to it. The pair weights are
                    the penalty factors this rule updates; sigma itself stays the game's.
     seed: seed 003's rule. Every drone minimizes Jhat_i^p = J_i + P_i / sigma_i^p, and the penalty
                    factors are updated (`sigma_update`, below).
     Both rules: every drone solves against its neighbours' proposals of iteration p - 1 (Jacobi;
     Gauss-Seidel: in index order, each against the latest proposals; colored: Gauss-Seidel over the
     classes of a greedy colouring of the graph of neighbours whose proposals come within the penalty's
     reach, the drones of a class, no two of them adjacent, at once; nash rule, schwarz: instead of best
     responses, the block of every player, the drones near it, bargains jointly, neighbourhood.py, block after
     block, each kept where the fleet's Nash product does not fall). Each proposal moves `relaxation`
     of the way from the previous one to the new solution (inputs blended, flown through the model):
     plain Jacobi (relaxation = 1) oscillates with period 2 when drones dodge each other; with `ascent`,
     relaxation in (1, 2] over-relaxes (successive over-relaxation: past the new solution, each extrapolated
     plan checked against its limits and planes, the overshoot refused or halved by `ascent`/`backtrack`). The seed
     rule's penalty-factor updates (`sigma_update`):
       literal:     log sigma_i^{p+1} = log sigma + sum_{j in N_i} log max(d_j - Jhat_j^p, gain_floor),
                    the seed's sigma * prod_j (d_j - Jhat_j^p) in log space. It has units of cost^|N_i|:
                    large gains leave sigma at its cap, and one neighbour without gain multiplies it by
                    gain_floor, so it swings between "no update" and "penalty x 1e6" (measured);
       normalized:  (default) the same product made scale-free: relative gains (d_j - Jhat_j)/max(|d_j|, 1)
                    clipped to [gain_floor, 1], geometric mean over N_i, so sigma_i = sigma x (typical
                    relative gain of the neighbours): the less they gain, the harder the penalty;
       fixed:       sigma_i = sigma (an ablation).
     Safeguards for all: sigma_i never increases from one iteration to the next and never falls below
     `sigma_min`.
     Stop when max_i |Jhat_i^p - Jhat_i^{p-1}| <= tolerance * scale_i (relative, so one tolerance fits
     costs of any scale) or at P_max: the seed rule's scale is max(1, |Jhat_i^{p-1}|), the nash rule's the
     gain |d_i - Jhat_i^{p-1}| (floored), as gains are small beside the costs.
     Nash rule, options: `ascent` keeps a drone's new proposal only where it does not lower the Nash
     log-product of the drones whose costs it enters (the weighted problem is the product's tangent, and a
     step along it can overshoot); `pattern` > 0 continues each iteration's joint move by that factor,
     doubled while the product rises (a pattern move, Hooke and Jeeves 1961: best responses move one drone
     at a time, and where the drones must move together each iteration's step is small); `rational_steps`
     (with `ascent`) also refuses a move that leaves a drone it touches newly worse off than its disagreement
     point, so under Gauss-Seidel no iteration has a loser and nobody falls back (but in a knot it can stall
     at d: every move crowds someone); `backtrack` = n (with `ascent`) halves a refused move and judges it
     again, up to n times, before the drone keeps its plan (a backtracking line search along the tangent).
     Under the nash rule (`patience` > 0) the bargaining keeps the joint profile with the largest Nash
     log-product of the step (iteration 0 included), stops after `patience` iterations without a better one
     and flies that profile: where relaxed Jacobi keeps moving without settling (a jam) it stops early and
     flies its best bargain, not its last.
     The right-hand rule's shift of the neighbours breaks the symmetry of the disagreement solve; under the
     nash rule the bargaining and the costs it compares see the neighbours unshifted (the game of nash.py).
  3. Individual rationality (nash rule): a drone whose final Jhat_i, at the final joint profile,
     exceeds d_i flies its disagreement plan instead (feasible and safe: it was solved under the same
     separating planes), counted in StepInfo.ir_fallbacks and logged at its disagreement point. Falling
     back can cascade (the returned plan crowds a neighbour's new one): with `rational_best` (and
     `patience`) the step flies whichever has the larger Nash product, that made-rational profile or the
     best profile of the bargaining in which nobody lost (the Nash bargaining solution is the best
     individually rational profile; the disagreement profile, iteration 0, is one).
  4. Each drone flies the first input of its final proposal of this step (the fleet's fallback when
     none of its solves succeeded), and the plans shift.

Logged per step and iteration (iteration 0 = the disagreement point): J, Jhat, P, sigma, d, gain = d - Jhat,
G = sum_i Jhat_i and the Nash log-product sum_i log max(d_i - Jhat_i, gain_floor). Under the nash rule
every row holds the true costs of the joint profile (unweighted penalty, all drones' latest proposals).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from nbsdmpc.errors import InputError
from nbsdmpc.io.bargaining_log import IR_TOL
from nbsdmpc.ocp.local import LocalCosts, LocalProblem, LocalSolution
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.planners.fleet import Fleet, FleetPlanner, LocalSettings, pair_slots
from nbsdmpc.planners.neighbourhood import BlockSolution, Neighbourhoods
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario

RULES = ("nash", "seed")
PATTERN_TRIES = 3  # a pattern move tries factors f, 2f + 1, 4f + 3 (the total move doubling)
MODES = ("jacobi", "gauss-seidel", "colored", "schwarz")
BLOCK_REACH = 1.5  # schwarz: a block holds the drones within this x the penalty's reach of its centre's plan
SIGMA_UPDATES = ("normalized", "literal", "fixed")


def _pairs(neighbors: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The neighbour pairs flattened: each pair's drone, its slot in the drone's list, and the neighbour."""
    owners, slots = pair_slots([len(nb) for nb in neighbors])
    return owners, slots, np.concatenate([*neighbors, np.zeros(0, int)])


@dataclass(frozen=True)
class StepProfiles:
    """The joint profiles of the last control step, for studies (nbsdmpc.studies.convergence): the neighbour
    sets, every drone's disagreement plan (decentralized) and its final proposal."""

    neighbors: list[np.ndarray]
    disagreement: list[LocalSolution]
    final: list[LocalSolution]


@dataclass(frozen=True)
class BargainingSettings:
    """The [planner.nbs] keys beyond the local MPC's (module docstring)."""

    bargaining: str = "nash"  # the rule: "nash" (toward the NBS) or "seed" (seed 003's sigma update)
    max_iterations: int = 10  # P_max
    tolerance: float = 1e-3  # epsilon, relative
    mode: str = "jacobi"  # or "gauss-seidel" (one at a time), "colored" (non-neighbours together), "schwarz" (neighbourhoods jointly)
    relaxation: float = 0.5  # fraction of the way to each new solution (above 1, up to 2: over-relaxation, with ascent)
    sigma_update: str = "normalized"  # or "literal", "fixed"
    gain_floor: float = 1e-3  # gains d_i - Jhat_i below this count as this (logs, weights, sigma updates)
    sigma_min: float = 1e-3  # penalty weight at most 10x its start (sigma = 0.01): measured 2x faster, no failures
    weight_cap: float = 100.0  # nash: the largest gain ratio g_i / g_j a pair weight 1 + g_i / g_j takes
    solve_iterations: int = 0  # gn-sqp: iterations per bargaining solve (inexact best responses; 0 = converge)
    patience: int = 2  # nash: stop after this many iterations without a better Nash product, fly the best (0 = off)
    rational_best: bool = False  # nash, patience: where falling back cascades, fly the best profile nobody lost in
    ascent: bool = False  # nash: a drone's new proposal only where it does not lower the product of those it touches
    pattern: float = 0.0  # nash: after each iteration try its move continued by this factor (0 = off), keep if better
    rational_steps: bool = False  # nash, ascent: nor where it leaves a drone it touches newly worse off than d
    backtrack: int = 0  # nash, ascent: a refused move is halved up to this many times before it is dropped

    def check(self, where: str) -> None:
        for key, choices in (("bargaining", RULES), ("mode", MODES), ("sigma_update", SIGMA_UPDATES)):
            if getattr(self, key) not in choices:
                raise InputError(f'{where}.{key}: unknown value "{getattr(self, key)}"; expected one of '
                                 f'{", ".join(choices)}')
        if not 0 < self.relaxation <= 2:
            raise InputError(f"{where}.relaxation: expected a number > 0 and <= 2, got {self.relaxation:g}")
        if self.relaxation > 1 and not (self.bargaining == "nash" and self.ascent):
            raise InputError(f"{where}.relaxation: a value above 1 (over-relaxation) needs bargaining = \"nash\" "
                             f"and ascent = true, which refuse the overshoot; got {self.relaxation:g}")
        if self.mode == "schwarz" and self.bargaining != "nash":
            raise InputError(f'{where}.mode: "schwarz" solves neighbourhood Nash bargaining problems, so it needs '
                             f'bargaining = "nash"; got "{self.bargaining}"')
        if self.patience < 0:
            raise InputError(f"{where}.patience: expected an integer >= 0, got {self.patience}")
        if self.solve_iterations < 0:
            raise InputError(f"{where}.solve_iterations: expected an integer >= 0, got {self.solve_iterations}")
        if self.max_iterations < 0 or not (self.tolerance > 0 and self.gain_floor > 0 and self.sigma_min > 0):
            raise InputError(f"{where}: expected max_iterations >= 0 and tolerance, gain_floor, sigma_min > 0")
        if self.backtrack < 0:
            raise InputError(f"{where}.backtrack: expected an integer >= 0, got {self.backtrack}")
        if not self.weight_cap > 0:
            raise InputError(f"{where}.weight_cap: expected a number > 0, got {self.weight_cap:g}")


@dataclass(frozen=True)
class Best:
    """The joint profile with the largest Nash log-product so far in a step's bargaining (`patience`)."""

    value: float
    iteration: int
    proposals: np.ndarray
    plans: list[LocalSolution]

    def update(self, value: float, iteration: int, proposals: np.ndarray, plans: list[LocalSolution]) -> "Best":
        """This profile if it has a larger product (by more than round-off), else self."""
        if value > self.value + IR_TOL * max(1.0, abs(self.value)):
            return Best(value, iteration, proposals, list(plans))
        return self


class NBSDMPC(FleetPlanner):
    """The planner `nbs`."""

    name = "nbs"
    settings_tables = (LocalSettings, BargainingSettings)  # the keys of [planner.nbs] (problem/settings.py)

    def __init__(self, **overrides):
        super().__init__(**overrides)
        self.last_step: StepProfiles | None = None
        self._gap_memo: tuple[list[LocalSolution], np.ndarray, np.ndarray] | None = None
        self._near_memo: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.neighbourhoods: Neighbourhoods | None = None  # schwarz: the block NLPs, built at the first step

    @staticmethod
    def read_settings(table: dict, where: str) -> tuple[LocalSettings, BargainingSettings]:
        """The local MPC's and the bargaining's settings of a [planner.nbs] table, checked."""
        settings, extra = LocalSettings.from_table(table, where, asdict(BargainingSettings()))
        bargain = BargainingSettings(**extra)
        bargain.check(where)
        return settings, bargain

    def configure(self, scenario: Scenario) -> None:
        """Read and check the settings of [planner.nbs] and the overrides (without building solvers)."""
        table = {**scenario.planner_settings(self.name), **self.overrides}
        self.settings, self.bargain = self.read_settings(table, f"{scenario.source}: planner.{self.name}")

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        self.configure(scenario)
        self.close()
        self.fleet = Fleet(scenario, reference, self.settings)
        self.costs = LocalCosts(self.fleet.model, self.fleet.shape)
        self.neighbourhoods = None

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        fleet, n = self.fleet, self.fleet.n
        nash = self.bargain.bargaining == "nash"
        start = time.perf_counter()
        solve_s = np.zeros(n)
        failed = 0
        predictions, neighbors = fleet.begin_step(k, states)
        sigma = np.full(n, self.settings.sigma)
        self._gap_memo = None  # (plans, proposals, gaps) of the last _gaps call of this step
        self._near_memo = None  # (proposals, pairs, near) of the last _near call of this step

        # 1. disagreement point: the decentralized joint profile
        current = fleet.solve(fleet.problems(k, states, u_prev, predictions, neighbors, 1 / sigma, True))
        solve_s += [s.solve_time_s for s in current]
        failed += sum(not s.success for s in current)
        proposals = self._proposals(predictions, current)
        evaluated = self._joint(k, states, u_prev, proposals, neighbors, sigma, current)
        last, current = (proposals, evaluated), list(evaluated)
        d = np.array([s.Jhat for s in current])  # d_i
        disagreement = list(current)
        rows = [self._log(k, 0, current, sigma, d)]

        # 2. bargaining
        jhat_prev, iterations = d, 0
        keep_best = nash and self.bargain.patience > 0  # the seed rule flies its last profile
        rational_best = keep_best and self.bargain.rational_best
        best = Best(rows[-1][0, -1], 0, proposals, list(current))
        best_rational = best  # the same, among the profiles in which no drone loses against d
        before = list(current)  # the joint profile at the start of the iteration
        schwarz = self.bargain.mode == "schwarz"
        if schwarz and self.bargain.max_iterations:
            self._begin_neighbourhoods(k, states, u_prev, proposals, neighbors, sigma, d, disagreement)
        for p in range(1, self.bargain.max_iterations + 1):
            iterations = p
            if schwarz:
                proposals, current, bad = self._schwarz_iteration(k, states, u_prev, proposals, neighbors, sigma,
                                                                  current, d, solve_s)
                last = (proposals, current)
            else:
                proposals, current, last, bad = self._best_responses(k, states, u_prev, proposals, neighbors, sigma,
                                                                     current, last, before, d, jhat_prev, solve_s)
            failed += bad
            before = list(current)
            jhat = np.array([s.Jhat for s in current])
            rows.append(self._log(k, p, current, sigma, d))
            converged = self._converged(jhat, jhat_prev, d if nash else None)
            if not nash:
                sigma = self._update_sigma(sigma, d, jhat, neighbors)
            jhat_prev = jhat
            if keep_best:
                best = best.update(rows[-1][0, -1], p, proposals, current)
                if rational_best and self._rational_profile(jhat, d):
                    best_rational = best_rational.update(rows[-1][0, -1], p, proposals, current)
            if converged or (keep_best and p - best.iteration >= self.bargain.patience):
                break
        if keep_best and best.iteration != iterations:
            proposals, current = best.proposals, list(best.plans)
            rows[-1] = self._log(k, iterations, current, sigma, d)  # a step's last rows: the outcome flown

        # 3. individual rationality: who would lose against its disagreement point flies that plan
        fallbacks = np.zeros(n, bool)
        if nash and iterations:
            current, fallbacks = self._rational(k, states, u_prev, proposals, neighbors, sigma, current,
                                                disagreement, d)
            if fallbacks.any():
                rows[-1] = self._log(k, iterations, current, sigma, d)
                if rational_best and best_rational.value > rows[-1][0, -1]:
                    proposals, current = best_rational.proposals, list(best_rational.plans)
                    fallbacks[:] = False
                    rows[-1] = self._log(k, iterations, current, sigma, d)

        # 4. apply the first inputs of the final proposals
        inputs, failures, rejected = fleet.accept(states, current)
        self.last_step = StepProfiles(neighbors, disagreement, list(current))
        return inputs, StepInfo(time.perf_counter() - start, solve_s, failures, fleet.plans.positions.copy(),
                                iterations=iterations, failed_solves=failed, detours=fleet.detouring(k),
                                log=np.vstack(rows), info_age=fleet.info_age(), infeasible=fleet.slack[0],
                                slack_m=fleet.slack[1], rejected=rejected, ir_fallbacks=int(fallbacks.sum()))

    # ---- pieces
    @staticmethod
    def _proposals(previous: np.ndarray, solutions: list[LocalSolution]) -> np.ndarray:
        """(N, H+1, 3) predicted positions: each successful plan's, else the previous proposal."""
        out = previous.copy()
        for s in solutions:
            if s.success:
                out[s.agent] = s.positions
        return out

    def _gaps(self, plans: list[LocalSolution], proposals: np.ndarray, neighbors: list[np.ndarray],
              agents: np.ndarray) -> np.ndarray:
        """(len(agents),) each of their plans' closest scaled distance to its neighbours' proposals over
        t = 1..H (inf: none). Within a step a gap is measured again only where the plan or one of those
        proposals changed since the last call (the bargaining moves a few drones per iteration)."""
        gaps = np.full(len(plans), np.nan)
        if self._gap_memo is not None:
            gaps = self._gap_memo[2].copy()
            gaps[self._changed(plans, proposals, neighbors, self._gap_memo[:2])] = np.nan
        fresh = agents[np.isnan(gaps[agents])]
        gaps[fresh] = self._measured_gaps(plans, proposals, neighbors, fresh)
        self._gap_memo = (list(plans), proposals.copy(), gaps)
        return gaps[agents]

    def _measured_gaps(self, plans: list[LocalSolution], proposals: np.ndarray, neighbors: list[np.ndarray],
                       agents: np.ndarray) -> np.ndarray:
        """`_gaps` measured for `agents`, nothing remembered."""
        rows, _ = pair_slots([len(neighbors[i]) for i in agents])
        others = np.concatenate([*(neighbors[i] for i in agents), np.zeros(0, int)])
        own = np.array([plans[i].positions[1:] for i in agents]).reshape(len(agents), self.fleet.H, 3)[rows]
        gaps = np.full(len(agents), np.inf)
        np.minimum.at(gaps, rows, self._closest(own, proposals[others, 1:]))
        return gaps

    def _closest(self, own: np.ndarray, others: np.ndarray) -> np.ndarray:
        """(P,) the closest scaled distance over t = 1..H of the pairs of paths own[p], others[p] (P, H, 3);
        a failed plan (NaN) counts as touching: re-solved and re-evaluated."""
        gap = (others - own) * self.fleet.scale
        squared = np.einsum("phk,phk->ph", gap, gap)
        squared[np.isnan(squared)] = 0.0
        return np.sqrt(squared.min(axis=1, initial=np.inf))

    def _reach(self) -> float:
        """The scaled distance within which two plans can touch each other's penalty (with a 5 % allowance)."""
        settings = self.fleet.settings
        return self.fleet.scenario.d_safe * (1 + settings.margin + settings.right_hand_bias) * 1.05

    def _neighbors_matter(self) -> bool:
        """Whether a plan's costs can depend on its neighbours beyond the collision penalty's reach."""
        fleet = self.fleet
        return fleet.settings.keep_connected or fleet.scenario.q_formation > 0 or fleet.links is not None

    def _affected(self, agents: np.ndarray, plans: list[LocalSolution], proposals: np.ndarray,
                  neighbors: list[np.ndarray]) -> np.ndarray:
        """The drones of `agents` that must solve again. Not one whose plan has zero penalty and stays farther
        than the penalty's reach from every neighbour's proposal: then its NLP is unchanged near the plan (P and
        its gradient vanish there, so sigma does not matter either) and the plan is still its optimum."""
        fleet = self.fleet
        if fleet.settings.keep_connected or fleet.scenario.q_formation > 0:
            return agents
        again = np.array([not plans[i].success or plans[i].P > 1e-12 for i in agents], bool)
        quiet = agents[~again]
        again[~again] = self._gaps(plans, proposals, neighbors, quiet) <= self._reach()
        return agents[again]

    @staticmethod
    def _changed(plans: list[LocalSolution], proposals: np.ndarray, neighbors: list[np.ndarray],
                 before: tuple[list[LocalSolution], np.ndarray]) -> np.ndarray:
        """(N,) whether drone i's plan, its proposal or a neighbour's proposal differs from `before` (plans,
        proposals)."""
        moved = np.any(proposals != before[1], axis=(1, 2))
        owners, _, others = _pairs(neighbors)
        near = np.bincount(owners, weights=moved[others], minlength=len(plans)) > 0
        return moved | near | np.array([a is not b for a, b in zip(plans, before[0])], bool)

    def _joint(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
               neighbors: list[np.ndarray], sigma: np.ndarray, plans: list[LocalSolution],
               last: tuple[np.ndarray, list[LocalSolution]] | None = None) -> list[LocalSolution]:
        """Every plan with its costs J, P, Jhat in the joint profile `proposals` (all drones' latest). With
        `last` = (proposals, plans) of an earlier call in this step (same sigma), only the drones whose plan
        or whose own or a neighbour's proposal changed since are evaluated again: the others' costs are
        those of the same plan in the same problem. Nor is a plan with P = 0 farther than the penalty's
        reach from every neighbour's proposal: its J does not involve the neighbours and its P stays 0."""
        dirty = np.ones(len(plans), bool)
        if last is not None:
            dirty = self._changed(plans, proposals, neighbors, (last[1], last[0]))
        if not self._neighbors_matter():  # J ignores the neighbours; P = 0 stays 0 beyond the penalty's reach
            reach = self.fleet.scenario.d_safe * (1 + self.fleet.settings.margin)
            quiet = np.flatnonzero(dirty & np.array([s.success and s.P == 0.0 for s in plans]))
            dirty[quiet[self._gaps(plans, proposals, neighbors, quiet) > reach]] = False
        agents = np.flatnonzero(dirty)
        if not len(agents):
            return list(plans)
        joint = self.fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False, agents,
                                    biased=self.bargain.bargaining != "nash")
        out = list(plans)
        for prob in joint:
            out[prob.agent] = self._evaluated(prob, plans[prob.agent])
        return out

    def _best_responses(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
                        neighbors: list[np.ndarray], sigma: np.ndarray, current: list[LocalSolution],
                        last: tuple, before: list[LocalSolution], d: np.ndarray, jhat_prev: np.ndarray,
                        solve_s: np.ndarray) -> tuple[np.ndarray, list[LocalSolution], tuple, int]:
        """One bargaining iteration of the modes jacobi, gauss-seidel and colored (module docstring, step 2):
        the new proposals and plans, the cache of the last joint evaluation and the failed solves."""
        fleet, nash, failed, current = self.fleet, self.bargain.bargaining == "nash", 0, list(current)
        weight = self._pair_weights(d, jhat_prev, neighbors) if nash else None
        for agents in self._order(neighbors, proposals):  # Jacobi: all against p - 1; else batch after batch
            agents = self._affected(agents, current, proposals, neighbors)
            if not len(agents):
                continue
            problems = fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False, agents, weight,
                                      biased=not nash)
            if self.bargain.solve_iterations:
                problems = [replace(prob, max_iter=self.bargain.solve_iterations) for prob in problems]
            solved = fleet.solve(problems)
            for sol in solved:
                solve_s[sol.agent] += sol.solve_time_s
                failed += not sol.success
            if nash:  # the plans' own costs, not the weighted objective they minimized
                problems = [self._unweighted(prob) for prob in problems]
                solved = [self._evaluated(prob, sol) for prob, sol in zip(problems, solved)]
            relaxed = self._relaxed(problems, [current[p.agent] for p in problems], solved)
            if nash and self.bargain.ascent:
                relaxed, last = self._ascent(k, states, u_prev, proposals, neighbors, sigma, current, last,
                                             problems, relaxed, d)
            for prob, sol in zip(problems, relaxed):
                current[prob.agent] = sol
            if self.bargain.mode != "jacobi":
                proposals = self._proposals(proposals, [current[i] for i in agents])
        proposals = self._proposals(proposals, current)
        if nash:
            evaluated = self._joint(k, states, u_prev, proposals, neighbors, sigma, current, last)
            last, current = (proposals, evaluated), list(evaluated)
            if self.bargain.pattern > 0:
                last = self._pattern_move(k, states, u_prev, neighbors, sigma, before, last, d)
                proposals, current = last[0], list(last[1])
        return proposals, current, last, failed

    def _begin_neighbourhoods(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
                              neighbors: list[np.ndarray], sigma: np.ndarray, d: np.ndarray,
                              disagreement: list[LocalSolution]) -> None:
        """schwarz: the step's game for the block NLPs (every drone's problem, unweighted, unshifted)."""
        fleet = self.fleet
        if self.neighbourhoods is None:
            self.neighbourhoods = Neighbourhoods(fleet.model, fleet.shape)
        problems = fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False, biased=False)
        penalty = np.array([s.P for s in disagreement]) / sigma
        self.neighbourhoods.begin(problems, neighbors, d, penalty)
        self._blocks_solved: dict[tuple, dict[int, LocalSolution]] = {}  # block -> the plans it was solved from

    def _schwarz_iteration(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
                           neighbors: list[np.ndarray], sigma: np.ndarray, plans: list[LocalSolution],
                           d: np.ndarray, solve_s: np.ndarray) -> tuple[np.ndarray, list[LocalSolution], int]:
        """One bargaining iteration of mode schwarz: every player's block, in index order, solved jointly from
        the profile the last block left (neighbourhood.py). A block none of whose inputs (the plans of A_c and
        of their neighbours) changed since it was last solved is not solved again. The new proposals and
        plans, the failed solves."""
        hoods, failed = self.neighbourhoods, 0
        usable = np.array([s.success for s in plans], bool) & ~self.fleet.dropped
        for c in np.flatnonzero(hoods.player & usable):
            block = self._block(c, proposals, usable)
            affected = hoods.affected(block)
            inputs = np.unique(np.concatenate([affected, *(neighbors[j] for j in affected)]))
            seen = self._blocks_solved.get(tuple(block.tolist()))
            if not usable[affected].all() or (seen is not None and all(plans[j] is seen[j] for j in inputs)):
                continue
            sol = hoods.solve(block, np.array([s.states for s in plans]), np.array([s.inputs for s in plans]),
                              proposals[:, 1:], np.array([s.Jhat for s in plans]))
            solve_s[c] += sol.solve_time_s
            failed += not sol.success
            if sol.success:
                proposals, plans = self._adopt(k, states, u_prev, proposals, neighbors, sigma, plans, d, block, sol)
            self._blocks_solved[tuple(block.tolist())] = {j: plans[j] for j in inputs}
        return proposals, plans, failed

    def _adopt(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
               neighbors: list[np.ndarray], sigma: np.ndarray, plans: list[LocalSolution], d: np.ndarray,
               block: np.ndarray, sol: BlockSolution) -> tuple[np.ndarray, list[LocalSolution]]:
        """The profile with the block's plans where every member's plan is safe, nobody is newly worse off than
        d (`_losers`: the NLP holds Jhat <= d only within Ipopt's tolerance) and the
        fleet's Nash log-product does not fall by them, else the profile as it was."""
        fleet = self.fleet
        altitude = np.repeat(fleet.altitude[block], fleet.H + 1)
        positions = fleet.model.positions(sol.states.reshape(-1, fleet.model.nx), altitude)
        positions = positions.reshape(len(block), fleet.H + 1, 3)
        if fleet.hard and not fleet.safe(block, positions).all():
            return proposals, plans
        moved = [replace(plans[j], status="schwarz", states=sol.states[r], inputs=sol.inputs[r],
                         positions=positions[r], J=np.nan, P=np.nan, Jhat=np.nan)  # costs: _joint's
                 for r, j in enumerate(block)]
        trial = list(plans)
        for s in moved:
            trial[s.agent] = s
        new = self._proposals(proposals, moved)
        trial = self._joint(k, states, u_prev, new, neighbors, sigma, trial, (proposals, plans))
        newly = self._losers(np.array([s.Jhat for s in trial]), d) & ~self._losers(np.array([s.Jhat for s in plans]), d)
        if not newly.any() and self._log_gains(d, trial).sum() >= self._log_gains(d, plans).sum():
            return new, trial
        return proposals, plans

    def _block(self, c: int, proposals: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """schwarz: drone c and the usable drones whose proposals come within BLOCK_REACH x the penalty's reach
        of c's over t = 1..H, at most the M nearest, in index order."""
        gap = (proposals[:, 1:] - proposals[c, 1:]) * self.fleet.scale
        distance = np.sqrt(np.einsum("nhk,nhk->nh", gap, gap).min(axis=1))
        distance[~usable] = np.inf
        distance[c] = -1.0
        near = np.flatnonzero(distance <= BLOCK_REACH * self._reach())
        return np.sort(near[np.argsort(distance[near], kind="stable")][: self.fleet.M + 1])

    def _rational(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
                  neighbors: list[np.ndarray], sigma: np.ndarray, plans: list[LocalSolution],
                  disagreement: list[LocalSolution], d: np.ndarray) -> tuple[list[LocalSolution], np.ndarray]:
        """The final plans made individually rational at the joint profile: every drone whose Jhat_i exceeds
        d_i flies its disagreement plan; a drone that still loses after falling back (its neighbours' plans
        changed) takes its neighbours back too, until nobody loses (at worst everyone flies the
        disagreement profile, where Jhat = d exactly). The plans and who fell back."""
        evaluated, plans, back = list(plans), list(plans), np.zeros(len(plans), bool)
        while True:
            lose = self._losers(np.array([s.Jhat for s in plans]), d)
            new = lose & ~back
            for i in np.flatnonzero(lose & back):
                new[neighbors[i]] = True
            new &= ~back
            if not new.any():
                return plans, back
            back |= new
            for i in np.flatnonzero(new):
                plans[i] = disagreement[i]
            last = (proposals, evaluated)
            proposals = self._proposals(proposals, [plans[i] for i in np.flatnonzero(new)])
            evaluated = self._joint(k, states, u_prev, proposals, neighbors, sigma, plans, last)
            plans = list(evaluated)

    def _ascent(self, k: int, states: np.ndarray, u_prev: np.ndarray, proposals: np.ndarray,
                neighbors: list[np.ndarray], sigma: np.ndarray, plans: list[LocalSolution],
                last: tuple[np.ndarray, list[LocalSolution]], problems: list[LocalProblem], new: list[LocalSolution],
                d: np.ndarray) -> tuple[list[LocalSolution], tuple]:
        """`new` (proposals of some drones, solved in `problems`) where each does not lower the Nash log-product
        of the drones whose costs its plan enters (itself and those that have it as a neighbour), judged with
        all of them moved; a drone that would lower it moves half as far, up to `backtrack` times, then keeps its
        plan. The weighted problem is the product's tangent, and a step along a tangent of the concave log can
        overshoot (measured in a knot of 20: 36.5, then 3.9, then -38.5). With `rational_steps` also a drone whose move
        leaves one of those drones newly worse off than d. Also the cache (proposals, plans) of the last joint
        evaluation."""
        base = self._joint(k, states, u_prev, proposals, neighbors, sigma, plans, last)
        kept = list(new)
        for halvings in range(self.bargain.backtrack + 1):
            trial = list(base)
            for sol in kept:
                trial[sol.agent] = sol
            trial = self._joint(k, states, u_prev, self._proposals(proposals, kept), neighbors, sigma, trial,
                                (proposals, base))
            refused = self._refused(d, base, trial, neighbors)
            again = [r for r, sol in enumerate(kept) if refused[sol.agent]]
            if not again or halvings == self.bargain.backtrack:
                break
            shorter = self._relaxed([problems[r] for r in again], [base[kept[r].agent] for r in again],
                                    [kept[r] for r in again], 0.5)
            for r, sol in zip(again, shorter):
                kept[r] = sol
        return [base[sol.agent] if refused[sol.agent] else sol for sol in kept], (proposals, base)

    def _refused(self, d: np.ndarray, base: list[LocalSolution], trial: list[LocalSolution],
                 neighbors: list[np.ndarray]) -> np.ndarray:
        """(N,) whether drone i's move, base -> trial, lowers the Nash log-product of the drones whose costs its
        plan enters (its own change and that of every drone j with i among its neighbours); with `rational_steps`
        also whether it leaves one of them (further) below its disagreement point."""
        change = self._log_gains(d, trial) - self._log_gains(d, base)
        owners, _, others = _pairs(neighbors)
        refused = change + np.bincount(others, weights=change[owners], minlength=len(base)) < 0
        if self.bargain.rational_steps:
            gain_before, gain_after = (d - np.array([s.Jhat for s in profile]) for profile in (base, trial))
            loses = (gain_after < -IR_TOL * np.maximum(1.0, np.abs(d))) & (gain_after < gain_before)
            refused |= loses | (np.bincount(others, weights=loses[owners], minlength=len(base)) > 0)
        return refused

    def _pattern_move(self, k: int, states: np.ndarray, u_prev: np.ndarray, neighbors: list[np.ndarray],
                      sigma: np.ndarray, before: list[LocalSolution], after: tuple[np.ndarray, list[LocalSolution]],
                      d: np.ndarray) -> tuple[np.ndarray, list[LocalSolution]]:
        """A pattern move (Hooke and Jeeves): the iteration's joint move, before -> after, continued by the factor
        `pattern` (inputs extrapolated, flown through the model; a drone whose continued plan is not safe keeps
        its plan), kept where its Nash log-product is larger. Best responses move one drone at a time; where the
        drones must move together (a knot that has to turn), each iteration's step is small and this repeats it."""
        proposals, plans = after
        moved = np.array([i for i, (b, a) in enumerate(zip(before, plans)) if a is not b and a.success and b.success],
                         int)
        if not len(moved):
            return after
        problems = [self._unweighted(prob) for prob in self.fleet.problems(k, states, u_prev, proposals, neighbors,
                                                                            1 / sigma, False, moved, biased=False)]
        best, factor = after, self.bargain.pattern
        for _ in range(PATTERN_TRIES):  # the continued move doubled while it gains
            continued = self._relaxed(problems, [before[i] for i in moved], [plans[i] for i in moved], 1.0 + factor)
            trial = list(plans)
            for i, plan in zip(moved, continued):
                trial[i] = plan
            trial_proposals = self._proposals(proposals, trial)
            trial = self._joint(k, states, u_prev, trial_proposals, neighbors, sigma, trial, after)
            if not self._log_gains(d, trial).sum() > self._log_gains(d, best[1]).sum():
                break
            best, factor = (trial_proposals, trial), 2 * factor + 1
        return best

    def _order(self, neighbors: list[np.ndarray], proposals: np.ndarray | None = None) -> list[np.ndarray]:
        """The batches of a bargaining iteration, solved one after another: Jacobi one batch of all drones;
        Gauss-Seidel one drone each, in index order; colored the classes of a greedy colouring of the
        neighbour graph made symmetric (each drone takes the smallest colour none of its lower-indexed
        neighbours has), in colour order. Given the `proposals`, only neighbours whose proposals come within
        the penalty's reach are adjacent (farther apart, neither's problem depends on the other's plan), so a
        sparse fleet keeps Jacobi's parallelism."""
        n = len(neighbors)
        if self.bargain.mode == "jacobi":
            return [np.arange(n)]
        if self.bargain.mode == "gauss-seidel":
            return [np.array([i]) for i in range(n)]
        owners, _, others = _pairs(neighbors)
        if proposals is not None and not self._neighbors_matter() and len(owners):
            near = self._near(proposals, owners, others)
            owners, others = owners[near], others[near]
        adjacent = [set() for _ in range(n)]
        for i, j in zip(owners.tolist(), others.tolist()):
            adjacent[i].add(j)
            adjacent[j].add(i)
        colour = np.zeros(n, int)
        for i in range(n):
            taken = {colour[j] for j in adjacent[i] if j < i}
            colour[i] = min(set(range(len(taken) + 1)) - taken)
        return [np.flatnonzero(colour == c) for c in range(colour.max() + 1)]

    def _near(self, proposals: np.ndarray, owners: np.ndarray, others: np.ndarray) -> np.ndarray:
        """(P,) whether the proposals of the neighbour pairs (owners, others) come within the penalty's reach;
        within a step measured again only for pairs with a moved proposal."""
        near, redo = np.zeros(len(owners), bool), np.ones(len(owners), bool)
        memo = self._near_memo
        if memo is not None and np.array_equal(memo[1], owners) and np.array_equal(memo[2], others):
            moved = np.any(proposals != memo[0], axis=(1, 2))
            near, redo = memo[3].copy(), moved[owners] | moved[others]
        near[redo] = self._closest(proposals[owners[redo], 1:], proposals[others[redo], 1:]) <= self._reach()
        self._near_memo = (proposals.copy(), owners, others, near)
        return near

    @staticmethod
    def _rational_profile(jhat: np.ndarray, d: np.ndarray) -> bool:
        """Whether no drone's Jhat_i exceeds d_i (by more than round-off, as `_rational` judges)."""
        return bool(np.all(jhat <= d + IR_TOL * np.maximum(1.0, np.abs(d))))

    @staticmethod
    def _losers(jhat: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Who is worse off than its disagreement point: Jhat_i > d_i beyond round-off (IR_TOL relative)."""
        return jhat > d + IR_TOL * np.maximum(1.0, np.abs(d))

    def _converged(self, jhat: np.ndarray, previous: np.ndarray, d: np.ndarray | None) -> bool:
        """max_i |Jhat_i^p - Jhat_i^(p-1)| <= tolerance x scale_i: the seed rule's scale is max(1, |Jhat_i^(p-1)|);
        the nash rule's the gain |d_i - Jhat_i^(p-1)| (floored as the weights'), as it bargains over gains,
        which are small beside the costs."""
        if d is None:
            scale = np.maximum(1.0, np.abs(previous))
        else:
            scale = np.maximum(np.abs(d - previous), self.bargain.gain_floor * np.maximum(1.0, np.abs(d)))
        return bool(np.all(np.abs(jhat - previous) <= self.bargain.tolerance * scale))

    def _pair_weights(self, d: np.ndarray, jhat: np.ndarray, neighbors: list[np.ndarray]) -> np.ndarray:
        """(N, M) the nash rule's weights 1 + g_i / g_j on drone i's penalty towards its neighbour in slot s
        (module docstring): gains floored at gain_floor max(|d|, 1), ratios capped at weight_cap."""
        gain = np.maximum(d - jhat, self.bargain.gain_floor * np.maximum(np.abs(d), 1.0))
        owners, slots, others = _pairs(neighbors)
        weight = np.ones((self.fleet.n, self.fleet.M))
        weight[owners, slots] = 1.0 + np.minimum(gain[owners] / gain[others], self.bargain.weight_cap)
        return weight

    @staticmethod
    def _unweighted(prob: LocalProblem) -> LocalProblem:
        """`prob` with every active pair penalty at weight 1: the problem whose J and P are the drone's costs."""
        return replace(prob, neighbor_mask=(prob.neighbor_mask > 0).astype(float))

    def _evaluated(self, prob: LocalProblem, sol: LocalSolution) -> LocalSolution:
        """`sol` with J, P and Jhat of its plan in `prob` (another joint profile or penalty factor)."""
        if not sol.success:
            return sol
        J, P = self.costs(prob, sol.states, sol.inputs)
        return replace(sol, J=J, P=P, Jhat=J + prob.sigma_inv * P)

    def _relaxed(self, problems: list[LocalProblem], previous: list[LocalSolution],
                 new: list[LocalSolution], fraction: float | None = None) -> list[LocalSolution]:
        """Each proposal moves a fraction `relaxation` of the way from the previous plan to the new solution
        (inputs blended, then flown through the model, all drones at once): damps the period-2 oscillation
        of plain Jacobi iterations. relaxation = 1 takes the new solutions as they are; a failed solve keeps
        the previous plan. Under the nash rule only drones that interact (a penalty in the previous or the new
        plan) are blended: the step 1/2 is what makes a Jacobi sweep descend on an objective coupled in pairs,
        and a drone coupled to no one takes its optimum."""
        out = [n if n.success else p for p, n in zip(previous, new)]
        coupled = (lambda p, n: p.P > 1e-12 or n.P > 1e-12) if self.bargain.bargaining == "nash" else (lambda p, n: True)
        blend = [r for r, (p, n) in enumerate(zip(previous, new)) if n.success and p.success and coupled(p, n)]
        fraction = self.bargain.relaxation if fraction is None else fraction
        if fraction == 1.0 or not blend:
            return out
        model, H = self.fleet.model, self.fleet.H
        old_u = np.array([previous[r].inputs for r in blend])
        inputs = model.project_inputs(old_u + fraction * (np.array([new[r].inputs for r in blend]) - old_u))
        drift = [problems[r].drift for r in blend]
        drift = None if all(d is None for d in drift) else np.array([np.zeros(3) if d is None else d for d in drift])
        states = model.rollout(np.array([problems[r].x0 for r in blend]), inputs, drift)  # (B, H+1, nx)
        altitude = np.array([problems[r].altitude for r in blend])
        positions = model.positions(states.reshape(-1, model.nx), np.repeat(altitude, H + 1)).reshape(len(blend), H + 1, 3)
        agents = np.array([problems[r].agent for r in blend])
        # the blend of two safe unicycle plans can cross a plane (the solution itself cannot): keep the solution
        safe = self.fleet.safe(agents, positions) if self.fleet.hard else np.ones(len(blend), bool)
        if fraction > 1.0:  # beyond the new solution the limits can break (a blend of two feasible plans keeps them)
            safe &= self._within_limits(agents, inputs, positions, np.array([problems[r].u_prev for r in blend]))
        for b, r in enumerate(blend):
            if safe[b]:
                out[r] = self._evaluated(problems[r], replace(new[r], states=states[b], inputs=inputs[b],
                                                              positions=positions[b]))
        return out

    def _within_limits(self, agents: np.ndarray, inputs: np.ndarray, positions: np.ndarray,
                       u_prev: np.ndarray) -> np.ndarray:
        """(B,) whether plans (B, H, nu) inputs, (B, H+1, 3) positions keep the input box, the rate limits and
        (hard) the workspace box their problems hold; the turn-radius limit is kept by project_inputs."""
        model, tol = self.fleet.model, 1e-9
        lb, ub = model.u_bounds
        ok = np.all((inputs >= lb - tol) & (inputs <= ub + tol), axis=(1, 2))
        rate = np.abs(np.diff(np.concatenate([u_prev[:, None], inputs], axis=1), axis=1))
        ok &= np.all(rate <= model.du_max + tol, axis=(1, 2))
        if self.fleet.hard:
            low, high = (corner[agents][:, None] for corner in self.fleet.boxes())
            ok &= np.all((positions[:, 1:] >= low - tol) & (positions[:, 1:] <= high + tol), axis=(1, 2))
        return ok

    def _update_sigma(self, sigma: np.ndarray, d: np.ndarray, jhat: np.ndarray,
                      neighbors: list[np.ndarray]) -> np.ndarray:
        """The penalty-factor update (module docstring), floored and never increasing."""
        if self.bargain.sigma_update == "fixed":
            return sigma
        if self.bargain.sigma_update == "literal":
            log_gain = np.log(np.maximum(d - jhat, self.bargain.gain_floor))
            log_new = np.array([log_gain[nb].sum() for nb in neighbors])
        else:  # normalized: geometric mean of the neighbours' relative gains
            log_gain = np.log(np.clip((d - jhat) / np.maximum(np.abs(d), 1.0), self.bargain.gain_floor, 1.0))
            log_new = np.array([log_gain[nb].mean() if len(nb) else 0.0 for nb in neighbors])
        new = np.exp(np.minimum(np.log(self.settings.sigma) + log_new, 700.0))
        return np.clip(np.minimum(new, sigma), self.bargain.sigma_min, None)

    def _log_gains(self, d: np.ndarray, plans: list[LocalSolution]) -> np.ndarray:
        """(N,) log max(d_i - Jhat_i, gain_floor): the terms of the Nash log-product the bargaining compares."""
        return np.log(np.maximum(d - np.array([s.Jhat for s in plans]), self.bargain.gain_floor))

    def _log(self, k: int, p: int, current: list[LocalSolution], sigma: np.ndarray, d: np.ndarray) -> np.ndarray:
        J = np.array([s.J for s in current])
        P = np.array([s.P for s in current])
        jhat = np.array([s.Jhat for s in current])
        n = len(J)
        gain = d - jhat
        nash = float(self._log_gains(d, current).sum())
        return np.column_stack([np.full(n, k), np.full(n, p), np.arange(n), J, jhat, P, sigma, d, gain,
                                np.full(n, jhat.sum()), np.full(n, nash)])
