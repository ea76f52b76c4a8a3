"""Centralized NMPC (seed 003's optimality reference): one Ipopt NLP over all drones.

The same tracking and effort costs, limits and workspace penalty as the local MPC; collisions are hard
constraints for every pair that can meet within the horizon (start distance <= 2 v_max H dt + d_safe
(1 + margin)), under the same rule as the local MPC by default (`collision = "hard"`): the separating
planes of the pair's committed plans (nbsdmpc/ocp/separation.py), joint here, n . (q_i - q_j) >= 2 b at both
ends of every interval, and every plan ends at rest, so the pair is d_safe apart in continuous time and
the committed plans are a feasible point of the next NLP. `collision = "distance"` is the earlier rule,
||Theta^-1 (p_i - p_j)||^2 >= (d_safe (1 + margin))^2 at the samples only. Obstacles are hard
constraints at the samples. The NLP is rebuilt only when a pair within reach is missing from
the current pair set, which holds every pair within `pair_slack` times the reach; otherwise it is
reused with new parameters and warm-started from the shifted previous solution; with `warm_duals` also from
the last solve's multipliers (unshifted), which cut Ipopt's iterations a step from about 7 to 4 and the time a
step by 1.75x on crossing_flows N = 50 (60 steps, the same energy to 1e-8).
A failed solve flies every drone's previous plan, and a symmetric standoff (drones stopped in front of
each other, a local minimum of the joint NLP) is broken by the deadlock rule; both from `nbsdmpc.planners.plans`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.ocp.local import SUCCESS_STATUSES, LocalSolution
from nbsdmpc.ocp.parallel import EXECUTOR_KEYS
from nbsdmpc.ocp.separation import TOLERANCE_M, chord_deviation, planes, scaling
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.problem.settings import read_settings
from nbsdmpc.planners.plans import Detours, Plans
from nbsdmpc.problem.faults import braking
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario


METIS = 5  # MUMPS's fill-reducing ordering METIS: a step 2.5x faster than its automatic choice on crossing_flows
# at N = 50, 1.6x at N = 100 (the same flights to round-off)


@dataclass(frozen=True)
class CentralSettings:
    sigma: float = 0.01  # the workspace penalty weight is 1/sigma, as in the local MPC
    margin: float = 0.05  # hard constraint at d_safe (1 + margin): room for the motion between samples
    pair_slack: float = 1.5  # the NLP holds every pair within pair_slack x reach
    max_iter: int = 500  # Ipopt iterations per solve
    tol: float = 1e-6  # Ipopt tolerance
    collision: str = "hard"  # "hard": separating planes of the committed plans, plans end at rest; "distance"
    warm_duals: bool = False  # start Ipopt from the last solve's multipliers too (same NLP): fewer iterations
    pair_penalty: bool = False  # also the local MPC's pair penalty, for both drones of every pair: min sum_i Jhat_i
    penalty_margin: float = 0.2  # pair_penalty acts below d_safe (1 + penalty_margin), the local MPC's margin

    def check(self, where: str) -> None:
        if self.collision not in ("hard", "distance"):
            raise InputError(f'{where}.collision: unknown value "{self.collision}"; expected one of hard, distance')
        if not (self.sigma > 0 and self.margin >= 0 and self.pair_slack >= 1 and self.max_iter >= 1
                and self.tol > 0 and self.penalty_margin >= 0):
            raise InputError(f"{where}: expected sigma > 0, margin >= 0, pair_slack >= 1, max_iter >= 1, tol > 0, "
                             "penalty_margin >= 0")


class CentralizedMPC:
    """The planner `central`."""

    name = "central"
    settings_tables = (CentralSettings,)  # and the executor keys, accepted and ignored (one NLP)

    def __init__(self, **overrides):
        # one NLP: nothing to spread over processes
        self.overrides = {k: v for k, v in overrides.items() if k not in EXECUTOR_KEYS}

    @staticmethod
    def read_settings(table: dict, where: str) -> CentralSettings:
        """The settings of a [planner.central] table (executor keys ignored: one NLP), checked."""
        return read_settings(CentralSettings, table, where, ignore=EXECUTOR_KEYS)

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        where = f"{scenario.source}: planner.{self.name}"
        self.settings = self.read_settings({**scenario.planner_settings(self.name), **self.overrides}, where)
        if scenario.q_formation > 0 or scenario.beta > 0:
            raise InputError(f"{scenario.source}: cost: the centralized MPC has no formation or temporal "
                             "term; expected cost.formation = 0 and cost.temporal = 0")
        self.scenario, self.reference = scenario, reference
        self.model = scenario.make_model()
        self.n, self.H = scenario.n_agents, scenario.horizon
        self.altitude = scenario.starts[:, 2].copy()
        self.hard = self.settings.collision == "hard"
        if self.hard and self.model.hover_error():
            raise InputError(f'{scenario.source}: limits: collision = "hard" needs plans that can end at rest, but '
                             f'{self.model.hover_error()}; expected v_min = 0 or collision = "distance"')
        self.plans = Plans(self.model, self.H, self.altitude, at_rest=self.hard)
        self.detours = Detours(self.n, self.H, scenario.d_safe, scenario.dt, reference)
        self.d_hard = scenario.d_safe * (1 + self.settings.margin)
        self.scale = scaling(scenario.downwash)
        delta = chord_deviation(self.model.accel_bound, scenario.dt, scenario.downwash)
        self.required = scenario.d_safe / 2 + delta + 1e-3 * scenario.d_safe  # b, with the local MPC's buffer
        self.reach = 2 * self.model.v_max * self.H * scenario.dt + self.d_hard
        self.pairs: frozenset = frozenset()
        self.nlp = None
        self.last_w: np.ndarray | None = None
        self.last_duals: dict[str, np.ndarray] = {}  # lam_x0, lam_g0 of the last successful solve (warm_duals)

    def set_reference(self, reference: Reference) -> None:
        """Follow `reference` from now on (a re-assignment after a dropout, faults.py)."""
        self.reference = self.detours.reference = reference

    def close(self) -> None:
        self.nlp = None

    # ---- the NLP
    def _build(self, pairs: frozenset) -> None:
        m, s, H, n = self.model, self.scenario, self.H, self.n
        nx, nu, O = m.nx, m.nu, len(s.obstacles)
        X = [ca.SX.sym(f"X{i}", nx, H + 1) for i in range(n)]
        U = [ca.SX.sym(f"U{i}", nu, H) for i in range(n)]
        x0 = ca.SX.sym("x0", nx, n)
        u_prev = ca.SX.sym("u_prev", nu, n)
        alt = ca.SX.sym("alt", n)
        p_ref = ca.SX.sym("p_ref", 3 * H, n)
        obs = ca.SX.sym("obs", 3 * H, max(O, 1))
        order = sorted(pairs)
        plane_n = ca.SX.sym("plane_n", 3 * H, len(order) if self.hard else 0)
        plane_b = ca.SX.sym("plane_b", H, len(order) if self.hard else 0)
        lo, hi = ca.DM(s.workspace_min), ca.DM(s.workspace_max)
        R = ca.DM(s.r)
        du = m.du_max
        rate = np.flatnonzero(np.isfinite(du)).tolist()
        J, P, g, lbg, ubg = 0, 0, [], [], []

        def add(expr, low, high):
            g.append(expr)
            lbg.append(np.broadcast_to(low, (expr.shape[0],)))
            ubg.append(np.broadcast_to(high, (expr.shape[0],)))

        pos = [[m.sym_position(X[i][:, h], alt[i]) for h in range(H + 1)] for i in range(n)]
        for i in range(n):
            add(X[i][:, 0] - x0[:, i], 0.0, 0.0)
            for h in range(H):
                add(X[i][:, h + 1] - m.f(X[i][:, h], U[i][:, h]), 0.0, 0.0)
                prev = u_prev[:, i] if h == 0 else U[i][:, h - 1]
                if rate:
                    add((U[i][:, h] - prev)[rate], -du[rate], du[rate])
                for expr, low, high in m.sym_path_constraints(X[i][:, h], U[i][:, h]):
                    add(expr, low, high)
                p = pos[i][h + 1]
                J += s.q * ca.sumsqr(p_ref[3 * h:3 * h + 3, i] - p) + ca.sumsqr(ca.sqrt(R) * U[i][:, h])
                P += ca.sumsqr(ca.fmax(0, lo - p)) + ca.sumsqr(ca.fmax(0, p - hi))
                for o, ob in enumerate(s.obstacles):
                    rel = p - obs[3 * h:3 * h + 3, o]
                    if ob.shape == "cylinder":
                        rel = rel[0:2]
                    add(ca.sumsqr(rel), (ob.radius + self.settings.margin * s.d_safe) ** 2, np.inf)
            if self.hard:  # the plan ends at rest
                for expr, low, high in m.sym_terminal(X[i][:, H], U[i][:, H - 1]):
                    add(expr, low, high)
        theta_inv = ca.DM([1.0, 1.0, 1.0 / s.downwash])
        for r, (i, j) in enumerate(order):
            for h in range(1, H + 1):
                rel = theta_inv * (pos[i][h] - pos[j][h])
                if not self.hard:
                    add(ca.sumsqr(rel), self.d_hard**2, np.inf)
                    continue
                for k in (h - 1, h) if h < H else (h - 1,):  # interval k ends at h; interval h starts at h
                    add(ca.dot(plane_n[3 * k:3 * k + 3, r], rel) - 2 * plane_b[k, r], 0.0, np.inf)

        if self.settings.pair_penalty:  # phi_ij enters P_i and P_j of the local MPC: twice in sum_i Jhat_i
            d_pen = s.d_safe * (1 + self.settings.penalty_margin)
            for i, j in order:
                for h in range(1, H + 1):
                    dist = ca.sqrt(ca.sumsqr(theta_inv * (pos[i][h] - pos[j][h])) + 1e-9)
                    P += 2 * ca.fmax(0, d_pen - dist) ** 2
        w = ca.vertcat(*[ca.vertcat(ca.vec(X[i]), ca.vec(U[i])) for i in range(n)])
        params = ca.vertcat(ca.vec(x0), ca.vec(u_prev), alt, ca.vec(p_ref), ca.vec(obs), ca.vec(plane_n),
                            ca.vec(plane_b))
        opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.max_iter": self.settings.max_iter, "ipopt.tol": self.settings.tol,
                "ipopt.mu_strategy": "adaptive", "ipopt.mumps_pivot_order": METIS}
        if self.settings.warm_duals:  # CasADi hands Ipopt the multipliers only with warm_start_init_point
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                         "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6})
        solver = ca.nlpsol("central", "ipopt", {"x": w, "p": params, "f": J + P / self.settings.sigma,
                                                "g": ca.vertcat(*g)}, opts)
        xlb, xub = m.x_bounds
        ulb, uub = m.u_bounds
        one_lb = np.concatenate([np.tile(xlb, H + 1), np.tile(ulb, H)])
        one_ub = np.concatenate([np.tile(xub, H + 1), np.tile(uub, H)])
        self.nlp = {"solver": solver, "lbg": np.concatenate(lbg), "ubg": np.concatenate(ubg),
                    "lbw": np.tile(one_lb, n), "ubw": np.tile(one_ub, n)}
        self.pairs, self.order = pairs, np.array(order, int).reshape(-1, 2)

    def _planes(self) -> tuple[np.ndarray, np.ndarray, int, float]:
        """The pairs' plane normals (3 H, P) and half-gaps b (H, P) of this step's committed plans (column-major
        like the NLP's parameters), the drones whose committed plans came closer than d_safe, and the largest
        miss (m)."""
        committed = self.plans.committed[1]
        i, j = self.order[:, 0], self.order[:, 1]
        plane = planes(committed[i], committed[j], self.scale, ahead=np.ones(len(i), bool))
        b = np.minimum(self.required, plane.half_gap)  # (P, H)
        miss = np.maximum(self.required - 1e-3 * self.scenario.d_safe - plane.half_gap, 0.0).max(axis=1, initial=0)
        short = miss > TOLERANCE_M
        drones = len(np.unique(self.order[short])) if short.any() else 0
        return (plane.normal.reshape(len(i), -1).T, b.T, drones, 2 * float(miss.max(initial=0.0)))

    def _pairs_needed(self, positions: np.ndarray, radius: float) -> frozenset:
        scaled = positions / np.array([1.0, 1.0, self.scenario.downwash])
        return frozenset(map(tuple, cKDTree(scaled).query_pairs(radius, output_type="ndarray")))

    # ---- one control step
    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        start = time.perf_counter()
        m, H, n, dt = self.model, self.H, self.n, self.scenario.dt
        positions = m.positions(states, self.altitude)
        self.detours.update(k, positions, self.plans.positions)
        if self.hard:
            self.plans.shifted(states)  # this step's committed plans
        if self.nlp is None or not self._pairs_needed(positions, self.reach) <= self.pairs:
            self._build(self._pairs_needed(positions, self.settings.pair_slack * self.reach))
            self.last_w, self.last_duals = None, {}
        times = (k + np.arange(1, H + 1)) * dt
        refs = self.detours.apply(k, self.reference.positions(times))  # (H, N, 3)
        obs = np.array([o.at(times) for o in self.scenario.obstacles]).reshape(
            len(self.scenario.obstacles), 3 * H)
        normal, b, infeasible, slack = self._planes() if self.hard else (np.zeros(0), np.zeros(0), 0, 0.0)
        params = np.concatenate([states.ravel(), u_prev.ravel(), self.altitude,
                                 refs.transpose(1, 0, 2).reshape(n, 3 * H).ravel(),
                                 obs.ravel() if len(obs) else np.zeros(3 * H), normal.ravel(order="F"),
                                 b.ravel(order="F")])
        guess = self._guess(states, u_prev, refs)
        lbw, ubw = self._pinned(k, states, u_prev)
        sol = self.nlp["solver"](x0=guess, p=params, lbx=lbw, ubx=ubw, lbg=self.nlp["lbg"], ubg=self.nlp["ubg"],
                                 **self.last_duals)
        stats = self.nlp["solver"].stats()
        w = np.asarray(sol["x"]).ravel()
        success = (bool(stats.get("success")) or stats.get("return_status") in SUCCESS_STATUSES) and bool(
            np.all(np.isfinite(w)))
        solutions = self._split(w, success, states)
        self.last_w = w if success else None
        warm = success and self.settings.warm_duals
        self.last_duals = {"lam_x0": np.asarray(sol["lam_x"]), "lam_g0": np.asarray(sol["lam_g"])} if warm else {}
        inputs, failures = self.plans.accept(states, solutions)
        elapsed = time.perf_counter() - start
        return inputs, StepInfo(elapsed, np.full(n, elapsed / n), failures, self.plans.positions.copy(),
                                failed_solves=int(not success), detours=self.detours.count(k),
                                infeasible=infeasible, slack_m=slack)

    def _pinned(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The NLP's variable bounds with the inputs of dropped drones (faults.py) fixed to the braking the
        plant flies for them: the NLP plans around what they do, not around plans they never fly."""
        lbw, ubw = self.nlp["lbw"], self.nlp["ubw"]
        dropped = np.flatnonzero(self.scenario.faults.dropped(k * self.scenario.dt, self.n))
        if not len(dropped):
            return lbw, ubw
        lbw, ubw = lbw.copy(), ubw.copy()
        m, H, b = self.model, self.H, self._block()
        _, inputs = braking(m, states[dropped], u_prev[dropped], H)  # (H, D, nu)
        for row, i in enumerate(dropped):
            start = i * b + m.nx * (H + 1)
            lbw[start:start + m.nu * H] = ubw[start:start + m.nu * H] = inputs[:, row].ravel()
        return lbw, ubw

    def _block(self) -> int:
        return self.model.nx * (self.H + 1) + self.model.nu * self.H

    def _split(self, w: np.ndarray, success: bool, states: np.ndarray) -> list[LocalSolution]:
        m, H, b = self.model, self.H, self._block()
        out = []
        for i in range(self.n):
            wi = w[i * b:(i + 1) * b]
            X = wi[: m.nx * (H + 1)].reshape(H + 1, m.nx)
            U = wi[m.nx * (H + 1):].reshape(H, m.nu)
            pos = m.positions(X, np.full(H + 1, self.altitude[i]))
            out.append(LocalSolution(i, success, "central", X, U, pos, 0.0, 0.0, 0.0, 0.0, 0))
        return out

    def _guess(self, states: np.ndarray, u_prev: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """The committed plans (hard: a feasible point), else the previous solution shifted by one step, else
        every drone's pursuit law."""
        m, H, b = self.model, self.H, self._block()
        blocks = []
        for i in range(self.n):
            if self.hard:
                X, U = self.plans.committed[2][i], self.plans.committed[0][i]
            elif self.last_w is not None:
                wi = self.last_w[i * b:(i + 1) * b]
                X = wi[: m.nx * (H + 1)].reshape(H + 1, m.nx)
                U = wi[m.nx * (H + 1):].reshape(H, m.nu)
                X = np.vstack([states[i], X[2:], X[-1:]])
                U = np.vstack([U[1:], U[-1:]])
            else:
                U = m.pursuit(states[i], u_prev[i], refs[:, i])
                X = [states[i]]
                for u in U:
                    X.append(m.step(X[-1], u)[0])
                X = np.vstack(X)
            blocks.append(np.concatenate([X.ravel(), U.ravel()]))
        return np.concatenate(blocks)
