"""NBS-DMPC (seed 003, DESIGN section 3): Nash bargaining over the drones' local MPC plans.

Per control step k:
  1. Disagreement point. Every drone solves its local NLP alone against its neighbours' shifted
     previous plans (decentralized MPC); d_i = Jhat_i = J_i + P_i / sigma of that non-cooperative joint
     profile, evaluated with every drone's decentralized plan.
  2. Bargaining, p = 1..P_max. Every drone minimizes Jhat_i^p = J_i + P_i / sigma_i^p against its
     neighbours' proposals of iteration p - 1 (Jacobi; Gauss-Seidel: in index order, each against the
     latest proposals), then the penalty factors are updated
         log sigma_i^{p+1} = log sigma + sum_{j in N_i} log max(d_j - Jhat_j^p, gain_floor)
     (the seed's sigma * prod_j (d_j - Jhat_j^p) in log space). Safeguards: gains are floored at
     `gain_floor` (a drone whose cost exceeds its disagreement point counts as gaining almost nothing),
     sigma_i never increases from one iteration to the next, and never falls below `sigma_min`.
     Stop when max_i |Jhat_i^p - Jhat_i^{p-1}| <= tolerance * max(1, |Jhat_i^{p-1}|) (relative, so one
     tolerance fits costs of any scale) or at P_max.
  3. Each drone flies the first input of its last successful proposal of this step (the fleet's
     fallback when it has none), and the plans shift.

Logged per step and iteration (iteration 0 = the disagreement point): J, Jhat, P, sigma, d, gain = d - Jhat,
G = sum_i Jhat_i and the Nash log-product sum_i log max(d_i - Jhat_i, gain_floor).
"""

from __future__ import annotations

import time

import numpy as np

from .errors import InputError
from .fleet import Fleet, LocalSettings
from .ocp import LocalCosts, LocalSolution
from .planning import StepInfo
from .reference import Reference
from .scenario import Scenario

COLUMNS = ("step", "iteration", "agent", "J", "Jhat", "P", "sigma", "d", "gain", "G", "nash_log_product")
MODES = ("jacobi", "gauss-seidel")
NBS_DEFAULTS = {"max_iterations": 10, "tolerance": 1e-3, "mode": "jacobi", "gain_floor": 1e-6,
                "sigma_min": 1e-8}


class NBSDMPC:
    """The planner `nbs`."""

    name = "nbs"

    def __init__(self, **overrides):
        self.overrides = overrides
        self.fleet: Fleet | None = None

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        where = f"{scenario.source}: planner.{self.name}"
        table = {**scenario.planner_settings(self.name), **self.overrides}
        self.settings, extra = LocalSettings.from_table(table, where, NBS_DEFAULTS)
        self.max_iterations = int(extra["max_iterations"])
        self.tolerance = float(extra["tolerance"])
        self.mode = str(extra["mode"])
        self.gain_floor = float(extra["gain_floor"])
        self.sigma_min = float(extra["sigma_min"])
        if self.mode not in MODES:
            raise InputError(f'{where}.mode: unknown value "{self.mode}"; expected one of {", ".join(MODES)}')
        if self.max_iterations < 0 or not self.tolerance > 0 or not self.gain_floor > 0 or not self.sigma_min > 0:
            raise InputError(f"{where}: expected max_iterations >= 0 and tolerance, gain_floor, sigma_min > 0")
        self.close()
        self.fleet = Fleet(scenario, reference, self.settings)
        self.costs = LocalCosts(self.fleet.model, self.fleet.shape)

    def close(self) -> None:
        if self.fleet is not None:
            self.fleet.close()
            self.fleet = None

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        fleet, n = self.fleet, self.fleet.n
        start = time.perf_counter()
        solve_s = np.zeros(n)
        predictions, neighbors = fleet.begin_step(k, states)
        sigma = np.full(n, self.settings.sigma)

        # 1. disagreement point: the decentralized joint profile
        solutions = fleet.solve(fleet.problems(k, states, u_prev, predictions, neighbors, 1 / sigma, True))
        solve_s += [s.solve_time_s for s in solutions]
        best = {s.agent: s for s in solutions if s.success}
        proposals = self._proposals(predictions, solutions)
        J, P = self._evaluate(k, states, u_prev, proposals, neighbors, sigma, solutions)
        d = J + P / sigma  # d_i
        rows = [self._log(k, 0, J, d, P, sigma, d)]

        # 2. bargaining
        jhat_prev, iterations = d, 0
        for p in range(1, self.max_iterations + 1):
            iterations = p
            if self.mode == "jacobi":
                problems = fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False)
                solutions = fleet.solve(problems)
                proposals = self._proposals(proposals, solutions)
            else:
                solutions = []
                for i in range(n):
                    prob = fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False,
                                          agents=np.array([i]))
                    sol = fleet.solve(prob)[0]
                    solutions.append(sol)
                    proposals = self._proposals(proposals, [sol])
            solve_s += [s.solve_time_s for s in solutions]
            best.update({s.agent: s for s in solutions if s.success})
            J = np.array([s.J for s in solutions])
            P = np.array([s.P for s in solutions])
            jhat = np.array([s.Jhat for s in solutions])
            rows.append(self._log(k, p, J, jhat, P, sigma, d))
            converged = np.all(np.abs(jhat - jhat_prev) <= self.tolerance * np.maximum(1.0, np.abs(jhat_prev)))
            sigma = self._update_sigma(sigma, d - jhat, neighbors)
            jhat_prev = jhat
            if converged:
                break

        # 3. apply the last successful proposals
        final = [best.get(i, solutions[i]) for i in range(n)]
        inputs, failures = fleet.accept(states, final)
        log = np.vstack(rows)
        return inputs, StepInfo(time.perf_counter() - start, solve_s, failures, fleet.plan_positions.copy(),
                                iterations=iterations, log=log)

    # ---- pieces
    @staticmethod
    def _proposals(previous: np.ndarray, solutions: list[LocalSolution]) -> np.ndarray:
        """(N, H+1, 3) predicted positions: each successful solution's, else the previous proposal."""
        out = previous.copy()
        for s in solutions:
            if s.success:
                out[s.agent] = s.positions
        return out

    def _evaluate(self, k, states, u_prev, proposals, neighbors, sigma, solutions) -> tuple[np.ndarray, np.ndarray]:
        """J_i, P_i of every drone's plan against everyone's proposals (the joint profile)."""
        problems = self.fleet.problems(k, states, u_prev, proposals, neighbors, 1 / sigma, False)
        values = [self.costs(prob, sol.states, sol.inputs) for prob, sol in zip(problems, solutions)]
        return np.array([v[0] for v in values]), np.array([v[1] for v in values])

    def _update_sigma(self, sigma: np.ndarray, gains: np.ndarray, neighbors: list[np.ndarray]) -> np.ndarray:
        """sigma_i <- sigma * prod_{j in N_i} gain_j, in log space, floored and never increasing."""
        log_gain = np.log(np.maximum(gains, self.gain_floor))
        log_new = np.array([np.log(self.settings.sigma) + log_gain[nb].sum() for nb in neighbors])
        return np.clip(np.minimum(np.exp(np.minimum(log_new, 700.0)), sigma), self.sigma_min, None)

    def _log(self, k, p, J, jhat, P, sigma, d) -> np.ndarray:
        n = len(J)
        gain = d - jhat
        nash = float(np.log(np.maximum(gain, self.gain_floor)).sum())
        return np.column_stack([np.full(n, k), np.full(n, p), np.arange(n), J, jhat, P, sigma, d, gain,
                                np.full(n, jhat.sum()), np.full(n, nash)])


def summarize(log: np.ndarray, rel_tol: float = 1e-9) -> dict:
    """Convergence figures of a bargaining log (rows of COLUMNS) for metrics and reports.

    - iterations per step (mean, max);
    - share of steps in which G = sum_i Jhat_i is non-increasing over the iterations 0..last (up to a
      relative rounding tolerance; seed 003 claims monotone decrease);
    - share of drone-steps whose final Jhat_i <= d_i (individual rationality of the outcome).
    """
    step, iteration, agent = log[:, 0], log[:, 1], log[:, 2]
    first_agent = agent == 0
    steps = np.unique(step)
    g_by_step = {k: log[first_agent & (step == k)] for k in steps}
    iterations, monotone = [], []
    for k, rows in g_by_step.items():
        rows = rows[np.argsort(rows[:, 1])]
        g = rows[:, COLUMNS.index("G")]
        iterations.append(int(rows[-1, 1]))
        monotone.append(bool(np.all(np.diff(g) <= rel_tol * np.maximum(1.0, np.abs(g[:-1])))))
    order = np.lexsort((iteration, agent, step))  # the last iteration's row of every (step, agent)
    keys = log[order][:, [0, 2]]
    is_last = np.append(np.any(keys[1:] != keys[:-1], axis=1), True)
    final = log[order][is_last]
    jhat, d = final[:, COLUMNS.index("Jhat")], final[:, COLUMNS.index("d")]
    rational = jhat <= d + rel_tol * np.maximum(1.0, np.abs(d))
    return {
        "bargaining_iterations_mean": float(np.mean(iterations)),
        "bargaining_iterations_max": int(np.max(iterations)),
        "g_monotone_share": float(np.mean(monotone)),
        "individual_rationality_share": float(np.mean(rational)),
    }
