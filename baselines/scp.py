"""Sequential convex programming for point-to-point transitions of double integrators (seeds 002/004's
offline baselines): centralized SCP (Augugliaro, Schoellig, D'Andrea 2012) and decoupled SCP (agents
one after another against the trajectories already fixed, incremental as in Chen et al. 2015).

Each agent's whole transition over [0, T] is planned at the scenario's dt (K = T / dt steps):

    min  sum_k ||a_i[k]||^2
    s.t. p[k+1] = p[k] + h v[k] + h^2/2 a[k],  v[k+1] = v[k] + h a[k]      (exact ZOH)
         p[0] = start, v[0] = 0,  p[K] = goal, v[K] = 0
         box limits on a, v (per axis) and p (the workspace)
         ||Theta^-1 (p_i(t) - p_j(t))|| >= r_hard  for every pair, at t = (k + m/S) h, m = 0..S-1
                                                   (Theta = diag(1, 1, c); p(t) is linear in p_k, v_k, a_k)

The non-convex collision constraint is replaced, around the previous iterate q, by its supporting
half-space n^T Theta^-1 (p_i - p_j) >= r_hard with n = Theta^-1 (q_i - q_j) / ||.||: the distance is
convex, so the half-space lies inside the feasible set and every feasible QP iterate is collision-free
at the samples. The QPs are solved through CasADi's conic interface with PIQP (sparse interior point)
by default. Measured on random_transition (shared 2-core machine, whole plan): N = 10 scp 1.5 s with
PIQP, 2.9 s with OSQP; N = 20 scp 2.7 s vs 5.8 s, dec-scp 1.2 s vs 2.1 s; qpOASES (dense active set)
had not finished dec-scp at N = 10 after 4 min (OSQP: 3 s). `qp_solver` picks osqp, piqp or qpoases.
Iteration 0 is the QP without collision constraints. All pairs are constrained, lazily: an iterate's
QP holds every (pair, step) that came within r_hard + pair_buffer in any earlier iterate, and an
iterate only counts as converged when no pair at any step is below r_hard - pair_tolerance, so pairs
never near each other cost no rows. (pair_buffer 0.5 instead of 0.1 made scp at N = 10 take 40 s
instead of 1.5 s: every coupling row adds fill-in to the KKT factorization.) Each linearized row has
a priced slack (see SCP._solve_qp). r_hard = d_safe (1 + margin) leaves room for the motion between
time points; S = substeps = 2 adds the half-steps (with rows at the samples only, a dec-scp drone
dashing past another at 3 m/s was converged but came to 0.28 m between two samples).

Converged = every position moved less than `tolerance` between two iterates and no pair is violated.
A non-converged SCP (iteration limit or a failed QP) is a failed solve: the agents fly the last
successful iterate (else they hold their start), counted in `failed_solves` and `solver_failures`.
The plan is made at step 0 (its wall time is that step's compute time) and flown open loop; the plant
is the model, so the flown trajectory is the planned one up to the QP's accuracy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from nbsdmpc.errors import InputError
from nbsdmpc.ocp.parallel import EXECUTOR_KEYS
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.problem.settings import read_settings
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario

QP_SOLVERS = ("osqp", "piqp", "qpoases")


@dataclass(frozen=True)
class SCPSettings:
    margin: float = 0.1  # r_hard = d_safe (1 + margin): room for the motion between time points
    substeps: int = 2  # collision rows at S time points per step (k + m/S) h, m = 0..S-1
    max_iterations: int = 30  # SCP iterations at most
    tolerance: float = 0.01  # m: converged when no position moved more than this between iterates
    pair_buffer: float = 0.1  # m: (pair, step) rows for every pair that came within r_hard + this
    pair_tolerance: float = 1e-3  # m: a pair below r_hard - this blocks convergence
    slack_weight: float = 1e3  # price of one metre of violation of a linearized row
    qp_solver: str = "piqp"  # measured fastest: see the module docstring
    qp_accuracy: float = 1e-4  # OSQP only: eps_abs = eps_rel (polished afterwards)

    def check(self, where: str) -> None:
        if not (self.margin >= 0 and self.substeps >= 1 and self.max_iterations >= 1 and self.tolerance > 0 and self.pair_buffer >= 0
                and self.pair_tolerance >= 0 and self.slack_weight > 0 and self.qp_accuracy > 0):
            raise InputError(f"{where}: expected margin >= 0, substeps >= 1, max_iterations >= 1, tolerance > 0, "
                             "pair_buffer >= 0, pair_tolerance >= 0, slack_weight > 0, qp_accuracy > 0")
        if self.qp_solver not in QP_SOLVERS:
            raise InputError(f"{where}.qp_solver: expected one of {', '.join(QP_SOLVERS)}, got {self.qp_solver!r}")


@dataclass(frozen=True)
class Transition:
    """What every agent must do: start and goal at rest, K steps of h, limits, workspace, safety."""

    starts: np.ndarray  # (N, 3)
    goals: np.ndarray  # (N, 3)
    K: int
    h: float
    a_max: float
    v_max: float
    lo: np.ndarray
    hi: np.ndarray
    scale: np.ndarray  # Theta^-1 diagonal (1, 1, 1/c)
    r_hard: float


@dataclass(frozen=True)
class SCPResult:
    """Positions (M, K+1, 3) and accelerations (M, K, 3) of the free agents, and how the SCP went."""

    positions: np.ndarray
    accelerations: np.ndarray
    converged: bool
    iterations: int
    status: str
    points: np.ndarray  # (M, K S + 1, 3) positions at the time points: what later agents avoid


# ---------------------------------------------------------------- the QP of one SCP iteration
def _block_dynamics(K: int, h: float) -> sp.csc_matrix:
    """Equality rows of one agent's ZOH dynamics over z = [p_0..p_K, v_0..v_K, a_0..a_{K-1}]."""
    I3 = sp.identity(3, format="csc")
    shift = sp.eye(K, K + 1, k=1) - sp.eye(K, K + 1)  # x[k+1] - x[k]
    take = sp.eye(K, K + 1)  # x[k]
    rows_p = sp.hstack([sp.kron(shift, I3), -h * sp.kron(take, I3), -0.5 * h**2 * sp.kron(sp.identity(K), I3)])
    rows_v = sp.hstack([sp.csc_matrix((3 * K, 3 * (K + 1))), sp.kron(shift, I3), -h * sp.kron(sp.identity(K), I3)])
    return sp.vstack([rows_p, rows_v]).tocsc()


def _to_dm(matrix: sp.spmatrix) -> ca.DM:
    m = sp.csc_matrix(matrix)
    m.sort_indices()
    sparsity = ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())
    return ca.DM(sparsity, m.data.tolist())


class SCP:
    """SCP for M free agents against F fixed trajectories (centralized: F = 0; decoupled: M = 1)."""

    def __init__(self, task: Transition, settings: SCPSettings, fixed: np.ndarray):
        self.task, self.settings = task, settings
        self.S = settings.substeps
        self.fixed = fixed  # (F, K S + 1, 3): the fixed agents at the time points (see _points)
        self.M, K = len(task.starts), task.K
        self.nz = 9 * K + 6
        self.lbz, self.ubz = self._bounds()
        self.dynamics = sp.block_diag([_block_dynamics(K, task.h)] * self.M, format="csc")
        cost = np.zeros(self.nz)
        cost[6 * (K + 1):] = 2.0
        self.H = sp.diags(np.tile(cost, self.M), format="csc")
        self.rows: dict[tuple[int, int, int], None] = {}  # (free a, other b, time point t), b >= M: fixed b - M;
        # insertion-ordered, rows only added, so the previous QP's solution and duals warm-start the next
        self.warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.sidesteps: dict[tuple[int, int], np.ndarray] = {}

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        t, K = self.task, self.task.K
        lb, ub = [], []
        for s, g in zip(t.starts, t.goals):
            p_lo, p_hi = np.tile(t.lo, (K + 1, 1)), np.tile(t.hi, (K + 1, 1))
            p_lo[0], p_hi[0], p_lo[K], p_hi[K] = s, s, g, g
            v_lo, v_hi = np.full((K + 1, 3), -t.v_max), np.full((K + 1, 3), t.v_max)
            v_lo[[0, K]], v_hi[[0, K]] = 0.0, 0.0
            lb.append(np.concatenate([p_lo.ravel(), v_lo.ravel(), np.full(3 * K, -t.a_max)]))
            ub.append(np.concatenate([p_hi.ravel(), v_hi.ravel(), np.full(3 * K, t.a_max)]))
        return np.concatenate(lb), np.concatenate(ub)

    def _point_coefficients(self, agent: int, t: int) -> list[tuple[int, float]]:
        """p(t) at time point t = k S + m, i.e. at (k + m/S) h: p_k + tau v_k + tau^2/2 a_k, tau = m h / S."""
        K, base = self.task.K, agent * self.nz
        k, m = divmod(t, self.S)
        tau = m * self.task.h / self.S
        terms = [(base + 3 * k, 1.0)]
        if m:
            terms += [(base + 3 * (K + 1) + 3 * k, tau), (base + 6 * (K + 1) + 3 * k, 0.5 * tau**2)]
        return terms

    def _near(self, P: np.ndarray, radius: float) -> set[tuple[int, int, int]]:
        """(a, b, t) of every free-free and free-fixed pair within `radius` (ellipsoidal) at time point t."""
        s = self.task.scale
        free = P * s
        found: set[tuple[int, int, int]] = set()
        if self.M > 1:
            diff = free[:, None] - free[None, :]  # (M, M, T, 3)
            a, b, k = np.nonzero(np.triu(np.ones((self.M, self.M), bool), 1)[:, :, None]
                                 & (np.linalg.norm(diff, axis=3) < radius))
            found |= set(zip(a.tolist(), b.tolist(), k.tolist()))
        if len(self.fixed):
            d = np.linalg.norm(free[:, None] - (self.fixed * s)[None], axis=3)  # (M, F, T)
            a, f, k = np.nonzero(d < radius)
            found |= set(zip(a.tolist(), (f + self.M).tolist(), k.tolist()))
        return found

    def _position(self, P: np.ndarray, b: int, k: int) -> np.ndarray:
        return P[b, k] if b < self.M else self.fixed[b - self.M, k]

    def _collision_rows(self, P: np.ndarray, rng: np.random.Generator) -> tuple[sp.csc_matrix, np.ndarray]:
        """The linearized rows n^T Theta^-1 (p_a(t) - p_b(t)) >= r_hard around the time points P."""
        s, r = self.task.scale, self.task.r_hard
        rows = list(self.rows)
        data, ri, ci, lower = [], [], [], np.full(len(rows), r)
        for row, (a, b, k) in enumerate(rows):
            q = (P[a, k] - self._position(P, b, k)) * s
            if np.linalg.norm(q) < 1e-6:
                q = self._sidestep(P, a, b, k, rng)
            c = q / np.linalg.norm(q) * s
            terms = [(i, w) for i, w in self._point_coefficients(a, k)]
            if b < self.M:
                terms += [(i, -w) for i, w in self._point_coefficients(b, k)]
            for i, w in terms:
                data += (w * c).tolist()
                ri += [row] * 3
                ci += list(range(i, i + 3))
            if b >= self.M:
                lower[row] += c @ self.fixed[b - self.M, k]
        A = sp.csc_matrix((data, (ri, ci)), shape=(len(rows), self.M * self.nz))
        return A, lower

    def _sidestep(self, P: np.ndarray, a: int, b: int, k: int, rng: np.random.Generator) -> np.ndarray:
        """A direction for a coincident pair: fixed per pair and across its relative motion, so the
        rows of neighbouring steps agree (random per row made the QP infeasible in a symmetric swap)."""
        if (a, b) not in self.sidesteps:
            self.sidesteps[(a, b)] = rng.normal(size=3)
        kk = min(k, P.shape[1] - 2)
        rel = (P[a, kk + 1] - P[a, kk]) - (self._position(P, b, kk + 1) - self._position(P, b, kk))
        d = self.sidesteps[(a, b)]
        if np.linalg.norm(rel) > 1e-9:
            d = d - (d @ rel) / (rel @ rel) * rel
        return d * self.task.scale

    def _solve_qp(self, P: np.ndarray | None, z0: np.ndarray | None, rng: np.random.Generator):
        """One QP: the dynamics, bounds and the linearized rows, each row with a slack s >= 0 priced
        w (s + s^2) with w = slack_weight, so a linearization that cannot hold yet (a head-on pair,
        whose rows flip sign at the crossing) still gives a solution to linearize again. (Without the
        slack that QP was infeasible; with the L1 term alone OSQP hit its iteration limit.)"""
        A_c, lower = (self._collision_rows(P, rng) if self.rows
                      else (sp.csc_matrix((0, self.M * self.nz)), np.zeros(0)))
        R, n_z, n_eq = len(lower), self.M * self.nz, self.dynamics.shape[0]
        A = sp.bmat([[self.dynamics, None], [A_c, sp.identity(R)]], format="csc") if R else self.dynamics
        H = sp.block_diag([self.H, sp.identity(R) * 2 * self.settings.slack_weight], format="csc")
        lba = np.concatenate([np.zeros(n_eq), lower])
        uba = np.concatenate([np.zeros(n_eq), np.full(R, np.inf)])
        H_dm, A_dm = _to_dm(H), _to_dm(A)
        solver = ca.conic("scp", self.settings.qp_solver, {"h": H_dm.sparsity(), "a": A_dm.sparsity()},
                          self._qp_options())
        args = {"h": H_dm, "g": np.concatenate([np.zeros(n_z), np.full(R, self.settings.slack_weight)]),
                "a": A_dm, "lba": lba, "uba": uba, "lbx": np.concatenate([self.lbz, np.zeros(R)]),
                "ubx": np.concatenate([self.ubz, np.full(R, np.inf)])}
        if self.warm is not None:
            x, lam_x, lam_a = self.warm
            new = R - (len(x) - n_z)
            args.update(x0=np.concatenate([x, np.zeros(new)]), lam_x0=np.concatenate([lam_x, np.zeros(new)]),
                        lam_a0=np.concatenate([lam_a, np.zeros(new)]))
        sol = solver(**args)
        stats = solver.stats()
        x = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success")) and bool(np.all(np.isfinite(x)))
        if ok:
            self.warm = (x, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_a"]).ravel())
        return x[:n_z], ok, str(stats.get("return_status", ""))

    def _qp_options(self) -> dict:
        eps = self.settings.qp_accuracy
        if self.settings.qp_solver == "osqp":
            return {"print_time": False, "error_on_fail": False,
                    "osqp": {"verbose": False, "eps_abs": eps, "eps_rel": eps, "max_iter": 20000,
                             "polish": True}, "warm_start_primal": True, "warm_start_dual": True}
        if self.settings.qp_solver == "piqp":
            return {"print_time": False, "error_on_fail": False}
        return {"print_time": False, "error_on_fail": False, "printLevel": "none", "sparse": True}

    def _rollout(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time points (M, K S + 1, 3) and accelerations the plant flies from the QP's (exact ZOH)."""
        t, K = self.task, self.task.K
        acc = np.clip(z.reshape(self.M, self.nz)[:, 6 * (K + 1):].reshape(self.M, K, 3), -t.a_max, t.a_max)
        return points(t.starts, acc, t.h, self.S), acc

    def run(self, rng: np.random.Generator) -> SCPResult:
        """Iterate the QPs until convergence or the iteration limit."""
        st = self.settings
        r = self.task.r_hard
        z, ok, status = self._solve_qp(None, None, rng)
        if not ok:
            return self._hold(f"QP 0 failed: {status}")
        P, acc = self._rollout(z)  # P: positions at the time points, samples every S
        for iteration in range(1, st.max_iterations + 1):
            violated = self._near(P, r - st.pair_tolerance)
            self.rows.update(dict.fromkeys(sorted(self._near(P, r + st.pair_buffer) - self.rows.keys())))
            z_new, ok, status = self._solve_qp(P, z, rng)
            if not ok:
                return self._result(P, acc, False, iteration, f"QP {iteration} failed: {status}")
            P_new, acc_new = self._rollout(z_new)
            change = float(np.max(np.abs(P_new - P)))
            z, P, acc = z_new, P_new, acc_new
            if change < st.tolerance and not violated and not self._near(P, r - st.pair_tolerance):
                return self._result(P, acc, True, iteration, "converged")
        return self._result(P, acc, False, st.max_iterations, "iteration limit")

    def _result(self, P: np.ndarray, acc: np.ndarray, converged: bool, iterations: int, status: str) -> SCPResult:
        return SCPResult(P[:, ::self.S], acc, converged, iterations, status, P)

    def _hold(self, status: str) -> SCPResult:
        t = self.task
        acc = np.zeros((self.M, t.K, 3))
        return self._result(points(t.starts, acc, t.h, self.S), acc, False, 0, status)


def points(starts: np.ndarray, acc: np.ndarray, h: float, S: int) -> np.ndarray:
    """(M, K S + 1, 3) positions at the time points (k + m/S) h of the exact ZOH flight from rest."""
    p, v = starts.copy(), np.zeros_like(starts)
    out = [p]
    for k in range(acc.shape[1]):
        for m in range(1, S + 1):
            tau = m * h / S
            out.append(p + tau * v + 0.5 * tau**2 * acc[:, k])
        p, v = out[-1], v + h * acc[:, k]
    return np.stack(out, axis=1)


# ---------------------------------------------------------------- the planners
class _OfflineSCP:
    """Plans the whole transition at step 0, then flies it open loop (zero acceleration afterwards)."""

    name = "scp"
    settings_tables = (SCPSettings,)  # and the executor keys, accepted and ignored (one process)

    def __init__(self, **overrides):
        # one process: the QPs are solved one after another
        self.overrides = {k: v for k, v in overrides.items() if k not in EXECUTOR_KEYS}

    @staticmethod
    def read_settings(table: dict, where: str) -> SCPSettings:
        """The settings of a [planner.scp] or [planner.dec-scp] table (executor keys ignored), checked."""
        return read_settings(SCPSettings, table, where, ignore=EXECUTOR_KEYS)

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        where = f"{scenario.source}: planner.{self.name}"
        self.settings = self.read_settings({**scenario.planner_settings(self.name), **self.overrides}, where)
        self.task = transition(scenario, reference, self.settings)
        self.scenario, self.rng = scenario, rng
        self.acc: np.ndarray | None = None
        self.plan: np.ndarray | None = None

    def close(self) -> None:
        pass

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        start = time.perf_counter()
        n, H = self.scenario.n_agents, self.scenario.horizon
        agent_s, failures, failed = np.zeros(n), 0, 0
        if self.acc is None:
            self.plan, self.acc, agent_s, failures, failed = self._plan()
        u = self.acc[:, k] if k < self.task.K else np.zeros((n, 3))
        steps = np.minimum(np.arange(k, k + H + 1), self.task.K)
        elapsed = time.perf_counter() - start
        if k > 0:
            agent_s = np.full(n, elapsed / n)
        return u, StepInfo(elapsed, agent_s, failures, self.plan[:, steps].copy(), failed_solves=failed)

    def _plan(self):
        raise NotImplementedError


class CentralizedSCP(_OfflineSCP):
    """The planner `scp`: all agents' trajectories in one QP per iteration."""

    name = "scp"

    def _plan(self):
        start = time.perf_counter()
        result = SCP(self.task, self.settings, np.zeros((0, self.task.K * self.settings.substeps + 1, 3))).run(self.rng)
        n = len(self.task.starts)
        self.iterations, self.status = result.iterations, result.status
        failed = int(not result.converged)
        elapsed = time.perf_counter() - start
        return result.positions, result.accelerations, np.full(n, elapsed / n), n * failed, failed


class DecoupledSCP(_OfflineSCP):
    """The planner `dec-scp`: agent i's SCP against the fixed trajectories of agents 0..i-1."""

    name = "dec-scp"

    def _plan(self):
        t = self.task
        n = len(t.starts)
        P, acc = np.zeros((n, t.K + 1, 3)), np.zeros((n, t.K, 3))
        Q = np.zeros((n, t.K * self.settings.substeps + 1, 3))
        agent_s, failed, statuses = np.zeros(n), 0, []
        for i in range(n):
            start = time.perf_counter()
            one = Transition(t.starts[i:i + 1], t.goals[i:i + 1], t.K, t.h, t.a_max, t.v_max, t.lo, t.hi,
                             t.scale, t.r_hard)
            result = SCP(one, self.settings, Q[:i]).run(self.rng)
            P[i], acc[i], Q[i] = result.positions[0], result.accelerations[0], result.points[0]
            failed += int(not result.converged)
            statuses.append(result.status)
            agent_s[i] = time.perf_counter() - start
        self.status = statuses
        return P, acc, agent_s, failed, failed


def transition(scenario: Scenario, reference: Reference, settings: SCPSettings) -> Transition:
    """The point-to-point task of a double-integrator scenario with one non-spinning keyframe.

    T is the keyframe's arrival when its leg is timed (arrive > depart), else the scenario's duration
    (a `step` leg: the goal is the reference from the start and the drones have the whole run)."""
    where = f"{scenario.source}"
    if scenario.model_name != "double_integrator":
        raise InputError(f"{where}: model: SCP plans double integrators; expected model = \"double_integrator\"")
    if len(reference.legs) != 1 or reference.legs[0].target.spin != 0:
        raise InputError(f"{where}: show: SCP plans one point-to-point transition; expected one [[show]] "
                         "keyframe without spin")
    if scenario.obstacles:
        raise InputError(f"{where}: obstacles: SCP here has no obstacle constraints; expected none")
    leg = reference.legs[0]
    horizon_t = leg.arrive if leg.arrive > leg.depart else scenario.duration
    K = max(round(horizon_t / scenario.dt), 1)
    model = scenario.make_model()
    goals = leg.target.at(np.array([leg.arrive]))[0]
    return Transition(scenario.starts.copy(), goals, K, scenario.dt, float(model.limits["a_max"]),
                      float(model.limits["v_max"]), scenario.workspace_min, scenario.workspace_max,
                      np.array([1.0, 1.0, 1.0 / scenario.downwash]), scenario.d_safe * (1 + settings.margin))
