"""Linear QP DMPC with on-demand collision constraints (seeds 002/004, Luis & Schoellig RA-L 2019).

Every drone solves one QP per control step over its input sequence U (K steps), with the prediction
P = A0 X0 + Λ U derived from the model's exact step (CasADi jacobians; the model must be linear):

    min  Σ_{h=K-κ+1..K} q ||p(h) - p_d(h)||²  +  Σ_h r ||u(h)||²  +  Σ_h s ||u(h) - u(h-1)||²
         + q_f Σ_{j ∈ F_i} Σ_{h=1..K} ||p(h) - p̂_j(h) - d_ij(h)||²     (formation keeping, seed 000)
         + Σ_m (ζ ε_m² - λ ε_m)                                  (soft variant only, ε_m <= 0)
    s.t. input box, position box (workspace shrunk by WORKSPACE_MARGIN), the model's state box (velocity),
         ν_mᵀ p(h_m) - ξ_m ε_m >= ρ_m                             (collision and obstacle rows)

with u(-1) the input applied in the previous step and p_d the reference (the assigned goal). The
formation term is on when the scenario's `[cost] formation` (q_f) is > 0: F_i are the
`max_constraints` nearest drones, p̂_j their previous plans shifted by one step and d_ij = p_d,i - p_d,j
the references' offset (as in `nbsdmpc.ocp.local`); q_f is used as given, against this QP's own weights.

Collision rows, on demand: from everyone's previous plans shifted by one step, drone i finds every
neighbour j predicted closer than r = d_safe (1 + margin) (ellipsoidal, Θ = diag(1, 1, c)) at some step,
and the pair's first conflict step k_c,ij; for each such neighbour (at most `max_constraints`, earliest
conflicts first, then closest) it adds one row at k_c,ij, the linearization of ||Θ⁻¹(p_i - p_j)|| >= r
around the previous predictions: with δ = p̂_i - p̂_j and ξ = ||Θ⁻¹ δ||, ν = Θ⁻² δ / ξ and
ρ = r - ξ + νᵀ p̂_i (a tangent plane of the ellipsoid, so the row is conservative). Luis & Schoellig put
all rows at the drone's single first conflict step k_c; that left conflicts with other neighbours at later
steps unconstrained, and at N = 100 (random_transition, seed 0) 7 pairs collided, 0 with per-pair steps.
No conflict, no row. `qp-dmpc` softens the rows with ε_ij <= 0; an infeasible QP is a failed solve that
flies the fallback of `nbsdmpc.planners.plans` (the previous plan shifted by one step, braking once it is used up).

`qp-dmpc-hard` replaces the on-demand rows by the recursively feasible construction of NBS-DMPC
(`nbsdmpc.ocp.separation`): every drone's committed plan is its previous plan shifted one step and ended at
rest; drone i keeps its side of the separating plane between its committed plan and that of each of its
`max_constraints` neighbours (the nearest now, ranked by how close the committed plans come) at both ends
of every interval, 2K - 1 rows per neighbour, with the half-gap b = r / 2 + a_bound h² / 8 (the chord
deviation covers the motion between samples), and its plan ends at rest (the model's terminal rows, linear
for the double integrator). The committed plan satisfies every row, so each QP is feasible: no slack.
A solved plan that crosses the plane to a drone outside its QP (any drone it could reach) is rejected and
the committed plan flown (counted as `unsafe_plans_rejected`). Stuck drones take the right-hand detours of
`nbsdmpc.planners.plans` (the deadlock rule), as BVC's drones do.

Obstacle rows, on demand in the same way (seed 000: "linearized and added on-demand if a violation
is predicted"): obstacle o is kept out of R_o = radius_o + margin d_safe (the scenario's radius already
holds seed 000's r_obs; the buffer covers the chord between samples). If drone i's previous plan enters
R_o, one row at the first such step k_o: the tangent plane of the obstacle's R_o sphere (vertical
cylinder: horizontal distance, a vertical plane) at the predicted point, ν = δ / ||δ|| and
ρ = ν ᵀ c_o(k_o) + R_o with δ = p̂_i(k_o) - c_o(k_o); c_o is the obstacle's scripted centre at that step
(`nbsdmpc.planners.fleet.obstacle_tracks`, as for NBS-DMPC). `qp-dmpc-hard` keeps instead the separating planes
between its committed plan and the obstacle's scripted centres (`separation.obstacle_planes`), beyond R_o plus
the chord deviation, at every interval.

Scenario features these planners do not model are refused with one line: temporal alignment
(`[cost] temporal`) and communication loss (`[faults] comm_loss`).

Each worker builds the solver once: the collision rows are a fixed maximum number, unused rows get
infinite bounds and zero coefficients, unused slacks are fixed to 0. DAQP (the default) is called through
its own interface on the dense QP: through CasADi's conic plugin the same solve costs about 1 ms more per
call, 4 times DAQP's own time (measured on the N = 50 random transition, same solutions to 2e-10). It starts
cold (no working set carried over between steps). qpOASES and OSQP go through `casadi.conic`, warm-started from
the shifted previous solution.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import casadi as ca
import daqp
import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.models import Model, make_model
from nbsdmpc.ocp.local import LocalSolution
from nbsdmpc.ocp.parallel import check_executor, make_executor
from nbsdmpc.planners.base import StepInfo
from nbsdmpc.planners.fleet import obstacle_tracks
from nbsdmpc.problem.settings import read_settings
from nbsdmpc.planners.plans import Detours, Plans
from nbsdmpc.problem.reference import Reference
from nbsdmpc.problem.scenario import Scenario
from nbsdmpc.ocp.separation import (TOLERANCE_M, chord_deviation, clearance, near_pairs, obstacle_planes, planes,
                                scaling)

WORKSPACE_MARGIN = 0.01  # m: the position box is imposed at the samples; a_max h² / 8 = 5 mm overshoot between
SOLVERS = ("daqp", "qpoases", "osqp")
BATCH = 64  # drones assembled at once: bounds the batch's memory (A is BATCH x rows x variables)
DAQP_STATUS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration limit", -5: "nonconvex", -6: "initial working set overdetermined"}


@dataclass(frozen=True)
class QPSettings:
    """Settings of the QP planners, read from the scenario's [planner.NAME] table."""

    kappa: int = 1  # terminal-gap steps κ: the goal is penalized over the last κ steps of the horizon
    q: float = 1000.0  # terminal-gap weight
    r: float = 1.0  # control-effort weight
    s: float = 10.0  # input-change weight
    zeta: float = 1.0  # quadratic slack weight ζ
    lam: float = 1e5  # linear slack weight λ (cost - λ ε with ε <= 0)
    margin: float = 0.2  # constraints and conflict detection use r = d_safe (1 + margin)
    max_constraints: int = 8  # collision rows per QP (closest conflicts first)
    solver: str = "daqp"  # daqp (its own interface) | qpoases | osqp (CasADi conic plugins)
    workers: int = 1  # worker processes (Ray actors); 1 = serial in this process, 0 = one per core
    executor: str = "local"  # local | ray (nbsdmpc.ocp.parallel)
    address: str = ""  # Ray cluster address HOST:PORT; "" = a local Ray

    def check(self, where: str) -> None:
        for key in ("q", "r", "s", "zeta", "lam"):
            if not getattr(self, key) >= 0:
                raise InputError(f"{where}.{key}: expected a number >= 0, got {getattr(self, key):g}")
        if self.r + self.s <= 0:
            raise InputError(f"{where}: expected r + s > 0 (the QP must be strictly convex)")
        if self.margin < 0:
            raise InputError(f"{where}.margin: expected a number >= 0, got {self.margin:g}")
        if self.kappa < 1 or self.max_constraints < 1 or self.workers < 0:
            raise InputError(f"{where}: expected kappa >= 1, max_constraints >= 1, workers >= 0")
        check_executor(self.executor, self.address, where)
        if self.solver not in SOLVERS:
            raise InputError(f"{where}.solver: expected one of {', '.join(SOLVERS)}, got \"{self.solver}\"")


@dataclass(frozen=True)
class Prediction:
    """P = A0 x0 + Λ U (positions at steps 1..K, stacked) and X = Ax x0 + Bx U (states), from the model."""

    A0: np.ndarray  # (3K, nx)
    Lam: np.ndarray  # (3K, nu K)
    Ax: np.ndarray  # (nx K, nx)
    Bx: np.ndarray  # (nx K, nu K)

    @classmethod
    def of(cls, model: Model, K: int) -> Prediction:
        """Stack the jacobians of the model's exact step; InputError if the model is not linear."""
        x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
        step, pos = model.sym_step(x, u), model.sym_position(x, ca.SX(0.0))
        jac = [ca.jacobian(step, x), ca.jacobian(step, u), ca.jacobian(pos, x)]
        if any(ca.depends_on(J, ca.vertcat(x, u)) for J in jac) or ca.depends_on(pos, u):
            raise InputError(f"model {model.name}: the QP planners need a linear model (double_integrator)")
        A, B, C = (np.array(ca.evalf(J)) for J in jac)
        nx, nu = model.nx, model.nu
        Ax, Bx = np.zeros((nx * K, nx)), np.zeros((nx * K, nu * K))
        power = np.eye(nx)
        for h in range(K):
            power = A @ power  # A^(h+1)
            Ax[nx * h: nx * (h + 1)] = power
            for j in range(h + 1):  # x(h+1) = A^(h+1) x0 + Σ_j A^(h-j) B u(j)
                Bx[nx * h: nx * (h + 1), nu * j: nu * (j + 1)] = np.linalg.matrix_power(A, h - j) @ B
        Cs = np.kron(np.eye(K), C)
        return cls(Cs @ Ax, Cs @ Bx, Ax, Bx)


def terminal_rows(model: Model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's rest rows lo <= G [x(K); u(K-1)] <= hi (`Model.sym_terminal`); InputError if not linear."""
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    rows = model.sym_terminal(x, u)
    g, xu = ca.vertcat(*(r[0] for r in rows)), ca.vertcat(x, u)
    G = ca.jacobian(g, xu)
    if ca.depends_on(G, xu):
        raise InputError(f"model {model.name}: the QP planners need linear rest rows")
    offset = np.array(ca.evalf(ca.substitute(g, xu, ca.DM.zeros(xu.numel())))).ravel()
    lo = np.concatenate([np.broadcast_to(r[1], (r[0].numel(),)) for r in rows]) - offset
    hi = np.concatenate([np.broadcast_to(r[2], (r[0].numel(),)) for r in rows]) - offset
    return np.array(ca.evalf(G)), lo, hi


@dataclass(frozen=True)
class QPShape:
    """Picklable recipe of one drone's QP: model, horizon, weights, limits and the collision-row layout."""

    model: str
    dt: float
    limits: dict
    horizon: int
    settings: QPSettings
    rows: int  # collision rows (maximum)
    slack_of_row: tuple[int, ...]  # slack index of each (collision or obstacle) row; () = hard rows
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    q_formation: float = 0.0  # q_f of the formation term (0 = off)
    formation_neighbors: int = 0  # |F_i|: drones in each formation term
    at_rest: bool = False  # the plan ends at rest (the model's terminal rows; qp-dmpc-hard)

    @property
    def slacks(self) -> int:
        return max(self.slack_of_row, default=-1) + 1

    def build(self) -> LocalQP:
        return LocalQP(self)


@dataclass(frozen=True)
class QPProblem:
    """One drone's QP data. Collision row m: ν_mᵀ p(steps[m]) - scale[m] ε >= rho[m] (steps in 1..K)."""

    agent: int
    x0: np.ndarray  # (nx,)
    u_prev: np.ndarray  # (nu,)
    p_goal: np.ndarray  # (K, 3) reference positions at steps 1..K
    steps: np.ndarray  # (R,) int, active rows first; R <= shape.rows
    normals: np.ndarray  # (R, 3)
    rho: np.ndarray  # (R,)
    scale: np.ndarray  # (R,) slack coefficient ξ (ignored by hard rows)
    new_step: bool = True
    formation: np.ndarray | None = None  # (K, 3) Σ_{j ∈ F_i} (p̂_j + d_ij) at steps 1..K (formation term)


def _triplets(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = sp.get_triplet()
    return np.asarray(rows, int), np.asarray(cols, int)


@dataclass(frozen=True)
class QPData:
    """The assembled QPs of a batch of drones (LocalQP.assemble), one row per drone: min ½ zᵀ H z + gᵀ z
    s.t. lba <= A z <= uba, lbx <= z <= ubx (H is the shape's, shared)."""

    x0: np.ndarray  # (P, nx) the drones' states
    free: np.ndarray  # (P, 3K) their positions at steps 1..K without input (A0 x0)
    g: np.ndarray  # (P, nz)
    A: np.ndarray  # (P, m, nz)
    lba: np.ndarray  # (P, m)
    uba: np.ndarray  # (P, m)
    lbx: np.ndarray  # (P, nz)
    ubx: np.ndarray  # (P, nz)


class LocalQP:
    """The QP of one shape and its solver, built once (DAQP direct, or a CasADi conic plugin warm-started per agent)."""

    def __init__(self, shape: QPShape):
        self.shape = shape
        st = shape.settings
        self.model = model = make_model(shape.model, shape.dt, shape.limits)
        K, nu, nx = shape.horizon, model.nu, model.nx
        self.K, self.nu, self.nx = K, nu, nx
        self.pred = pred = Prediction.of(model, K)
        self.nU, self.nS, self.R = nu * K, shape.slacks, shape.rows
        # cost: ½ zᵀ H z + gᵀ z
        kappa = min(st.kappa, K)
        self.Qt = np.kron(np.diag((np.arange(K) >= K - kappa).astype(float)), np.eye(3)) * st.q
        D = np.eye(self.nU) - np.eye(self.nU, k=-nu)  # ΔU, u(-1) enters the linear term
        self.qf = shape.q_formation * shape.formation_neighbors  # Σ_j q_f ||p - t_j||² = qf ||p||² - ...
        HU = 2 * (pred.Lam.T @ self.Qt @ pred.Lam + st.r * np.eye(self.nU) + st.s * D.T @ D
                  + self.qf * pred.Lam.T @ pred.Lam)
        H = np.zeros((self.nU + self.nS,) * 2)
        H[: self.nU, : self.nU] = HU
        H[self.nU:, self.nU:] = 2 * st.zeta * np.eye(self.nS)
        self.H = H
        self.H_sp = ca.sparsify(ca.DM(H)).sparsity()
        # constraints: position box rows, finite state-bound rows, collision rows
        x_lo, x_hi = model.x_bounds
        self.state_rows = np.flatnonzero(np.isfinite(np.tile(x_lo, K)) | np.isfinite(np.tile(x_hi, K)))
        self.bounds_lo = np.concatenate([np.tile(np.asarray(shape.workspace_min) + WORKSPACE_MARGIN, K),
                                         np.tile(x_lo, K)[self.state_rows]])
        self.bounds_hi = np.concatenate([np.tile(np.asarray(shape.workspace_max) - WORKSPACE_MARGIN, K),
                                         np.tile(x_hi, K)[self.state_rows]])
        self.static_A = np.vstack([pred.Lam, pred.Bx[self.state_rows]])
        self.static_b = np.vstack([pred.A0, pred.Ax[self.state_rows]])
        if shape.at_rest:  # the plan ends at rest (the model's terminal rows, linear here): G [x(K); u(K-1)] in [lo, hi]
            G, lo, hi = terminal_rows(model)
            last_u = np.zeros((nu, self.nU))
            last_u[:, -nu:] = np.eye(nu)
            end_A = np.vstack([pred.Bx[-nx:], last_u])
            end_b = np.vstack([pred.Ax[-nx:], np.zeros((nu, nx))])
            self.static_A = np.vstack([self.static_A, G @ end_A])
            self.static_b = np.vstack([self.static_b, G @ end_b])
            self.bounds_lo, self.bounds_hi = np.concatenate([self.bounds_lo, lo]), np.concatenate([self.bounds_hi, hi])
        self.Lam_steps = pred.Lam.reshape(K, 3, self.nU)  # Λ's rows of the position at each step
        self.S = len(self.static_A)
        pattern = np.zeros((self.S + self.R, self.nU + self.nS))
        pattern[: self.S, : self.nU] = self.static_A != 0
        pattern[self.S:, : self.nU] = 1
        for m, j in enumerate(shape.slack_of_row):
            pattern[self.S + m, self.nU + j] = 1
        self.A_sp = ca.sparsify(ca.DM(pattern)).sparsity()
        self.A_rows, self.A_cols = _triplets(self.A_sp)
        self.H_vals = H[_triplets(self.H_sp)]
        opts = {"error_on_fail": False, "verbose": False}
        if st.solver == "qpoases":
            opts.update(printLevel="none", sparse=False)
        elif st.solver == "osqp":
            opts.update(osqp={"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "polish": True,
                              "max_iter": 20000}, warm_start_primal=True, warm_start_dual=True)
        self.solver = None if st.solver == "daqp" else ca.conic("qp", st.solver, {"h": self.H_sp, "a": self.A_sp}, opts)
        u_lo, u_hi = model.u_bounds
        self.lbx = np.concatenate([np.tile(u_lo, K), np.full(self.nS, -np.inf)])
        self.ubx = np.concatenate([np.tile(u_hi, K), np.zeros(self.nS)])
        self.warm: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.QtLam = self.Qt @ pred.Lam
        self.daqp: daqp.Model | None = None  # DAQP's workspace, set up at the first solve

    def __getstate__(self) -> dict:
        """A checkpoint leaves DAQP's workspace out (a C object it cannot pickle): every solve starts cold from
        the problem's own data, and the next one sets the workspace up again."""
        return {**self.__dict__, "daqp": None}

    def linear_terms(self, problems: list[QPProblem], free: np.ndarray) -> np.ndarray:
        """(P, nz) g of the cost ½ zᵀ H z + gᵀ z of each drone's problem (the constant is left out), from the
        positions without input `free` (P, 3K)."""
        st, nU = self.shape.settings, self.nU
        goals = np.stack([p.p_goal.reshape(-1) for p in problems])
        g = np.full((len(problems), nU + self.nS), -st.lam)
        g[:, :nU] = 2 * (free - goals) @ self.QtLam
        g[:, : self.nu] -= 2 * st.s * np.stack([p.u_prev for p in problems])  # u(-1) in the first input change
        if self.qf > 0:
            targets = np.stack([p.formation.reshape(-1) for p in problems])
            g[:, :nU] += 2 * (self.qf * free - self.shape.q_formation * targets) @ self.pred.Lam
        return g

    def cost(self, p: QPProblem, U: np.ndarray) -> float:
        """The QP's cost of the input sequence U (no slack), up to a constant."""
        z = np.concatenate([np.ravel(U), np.zeros(self.nS)])
        return float(0.5 * z @ self.H @ z + self.linear_terms([p], (self.pred.A0 @ p.x0)[None])[0] @ z)

    def assemble(self, problems: list[QPProblem]) -> QPData:
        """The QPs of a batch of drones, built at once: static rows, then each drone's collision and obstacle
        rows ν_mᵀ (A0 x0 + Λ U)(steps[m]) - scale[m] ε >= rho[m], unused rows free and their slacks fixed to 0."""
        P, S, R, nU = len(problems), self.S, self.R, self.nU
        x0 = np.stack([p.x0 for p in problems])
        free = x0 @ self.pred.A0.T
        at, normals, rho, scale, used = self._padded_rows(problems)
        A = np.zeros((P, S + R, nU + self.nS))
        A[:, :S, :nU] = self.static_A
        A[:, S:, :nU] = (normals.reshape(-1, 1, 3) @ self.Lam_steps[at.ravel()]).reshape(P, R, nU)
        at_step = free.reshape(P, self.K, 3)[np.arange(P)[:, None], at]  # (P, R, 3) at each row's step
        lba = np.concatenate([self.bounds_lo - x0 @ self.static_b.T,
                              np.where(used, rho - np.sum(normals * at_step, axis=2), -np.inf)], axis=1)
        uba = np.full((P, S + R), np.inf)
        uba[:, :S] = self.bounds_hi - x0 @ self.static_b.T
        lbx, ubx = np.tile(self.lbx, (P, 1)), np.tile(self.ubx, (P, 1))
        if self.nS:
            slack = nU + np.asarray(self.shape.slack_of_row)
            A[:, S + np.arange(R), slack] = -scale
            lbx[:, nU:] = 0.0  # unused slacks fixed to 0
            lbx[:, slack] = np.where(used, -np.inf, 0.0)
        return QPData(x0, free, self.linear_terms(problems, free), A, lba, uba, lbx, ubx)

    def _padded_rows(self, problems: list[QPProblem]) -> tuple[np.ndarray, ...]:
        """Every drone's rows padded to R: step index (0-based), normals, rho, scale and which are used."""
        P, R = len(problems), self.R
        at, rho, scale = np.zeros((P, R), int), np.zeros((P, R)), np.zeros((P, R))
        normals = np.zeros((P, R, 3))
        counts = np.array([len(p.steps) for p in problems])
        for i, p in enumerate(problems):
            n = counts[i]
            at[i, :n], normals[i, :n], rho[i, :n], scale[i, :n] = p.steps - 1, p.normals, p.rho, p.scale
        return at, normals, rho, scale, np.arange(R) < counts[:, None]

    def solve(self, p: QPProblem) -> LocalSolution:
        """Assemble and solve the QP of one drone (solve_batch of one)."""
        return self.solve_batch([p])[0]

    def solve_batch(self, problems: list[QPProblem]) -> list[LocalSolution]:
        """Solve the QPs of a batch of drones, in chunks of BATCH: data assembled and plans read out for the whole
        chunk at once, one solver call per drone; success False when the solver fails (infeasible)."""
        return [s for c in range(0, len(problems), BATCH) for s in self._solve_chunk(problems[c: c + BATCH])]

    def _solve_chunk(self, problems: list[QPProblem]) -> list[LocalSolution]:
        if not problems:
            return []
        K, nU, pred = self.K, self.nU, self.pred
        q = self.assemble(problems)
        out = [self._daqp(q, i) if self.solver is None else self._conic(p, q, i) for i, p in enumerate(problems)]
        Z = np.stack([z for z, *_ in out])
        X = (q.x0 @ pred.Ax.T + Z[:, :nU] @ pred.Bx.T).reshape(len(problems), K, self.nx)
        positions = (q.free + Z[:, :nU] @ pred.Lam.T).reshape(len(problems), K, 3)
        J = 0.5 * np.einsum("pz,pz->p", Z @ self.H, Z) + np.einsum("pz,pz->p", q.g, Z)
        slack = np.abs(Z[:, nU:]).sum(axis=1)
        solutions = []
        for i, (p, (_, status, iterations, success, elapsed)) in enumerate(zip(problems, out)):
            cost = float(J[i]) if success else float("inf")
            solutions.append(LocalSolution(p.agent, success, status, np.vstack([p.x0[None], X[i]]),
                                           Z[i, :nU].reshape(K, self.nu), np.vstack([p.x0[None, :3], positions[i]]),
                                           cost, float(slack[i]) if success else 0.0, cost, elapsed, iterations))
        return solutions

    def _daqp(self, q: QPData, i: int) -> tuple[np.ndarray, str, int, bool, float]:
        """Problem i of the batch through DAQP's own interface: one workspace, updated and solved from scratch."""
        upper, lower = np.concatenate([q.ubx[i], q.uba[i]]), np.concatenate([q.lbx[i], q.lba[i]])
        start = time.perf_counter()
        if self.daqp is None:
            self.daqp = daqp.Model()
            self.daqp.setup(self.H, q.g[i], q.A[i], upper, lower)
            self.cold = np.zeros(len(upper), np.int32)
        self.daqp.update(f=q.g[i], A=q.A[i], bupper=upper, blower=lower, sense=self.cold)
        z, _, flag, info = self.daqp.solve()
        elapsed = time.perf_counter() - start
        return z, DAQP_STATUS.get(flag, f"exit flag {flag}"), int(info["iterations"]), flag > 0, elapsed

    def _conic(self, p: QPProblem, q: QPData, i: int) -> tuple[np.ndarray, str, int, bool, float]:
        """Problem i of the batch through CasADi's conic plugin, warm-started from the shifted previous solution."""
        x0, lam_x0, lam_a0 = self._warm_start(p)
        start = time.perf_counter()
        a = ca.DM(self.A_sp, q.A[i][self.A_rows, self.A_cols])
        out = self.solver(h=ca.DM(self.H_sp, self.H_vals), g=q.g[i], a=a, lba=q.lba[i], uba=q.uba[i], lbx=q.lbx[i],
                          ubx=q.ubx[i], x0=x0, lam_x0=lam_x0, lam_a0=lam_a0)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        z = np.array(out["x"]).ravel()
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(z)))
        if success:
            self.warm[p.agent] = (z, np.array(out["lam_x"]).ravel(), np.array(out["lam_a"]).ravel())
        else:
            self.warm.pop(p.agent, None)
        return z, str(stats.get("return_status", "")), int(stats.get("iter_count", 0) or 0), success, elapsed

    def _warm_start(self, p: QPProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous solution shifted by one step (inputs; slacks and multipliers of rows reset)."""
        nz, na = self.nU + self.nS, self.S + self.R
        if p.agent not in self.warm:
            return np.zeros(nz), np.zeros(nz), np.zeros(na)
        z, lam_x, lam_a = (v.copy() for v in self.warm[p.agent])
        if p.new_step:
            nu = self.nu
            z[: self.nU - nu], lam_x[: self.nU - nu] = z[nu: self.nU], lam_x[nu: self.nU]
        z[self.nU:], lam_x[self.nU:], lam_a[self.S:] = 0.0, 0.0, 0.0
        return z, lam_x, lam_a


@dataclass(frozen=True)
class Rows:
    """Collision rows of one drone (see QPProblem)."""

    steps: np.ndarray
    normals: np.ndarray
    rho: np.ndarray
    scale: np.ndarray

    @staticmethod
    def none() -> Rows:
        return Rows(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), np.zeros(0))

    def __add__(self, other: Rows) -> Rows:
        """These rows, then `other`'s."""
        if not len(other.steps):
            return self
        return Rows(*(np.concatenate([a, b]) for a, b in
                      zip((self.steps, self.normals, self.rho, self.scale),
                          (other.steps, other.normals, other.rho, other.scale))))


def clearance_offsets(positions: np.ndarray, centers: np.ndarray, cylinder: np.ndarray) -> np.ndarray:
    """(O, ..., 3) positions (..., 3) minus the obstacles' centres (O, ..., 3); z zeroed for vertical cylinders."""
    delta = positions[None] - centers
    delta[cylinder, ..., 2] = 0.0
    return delta


def conflicts(q: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every ordered pair (i, j) of plans q (N, K, 3) (scaled: Θ⁻¹ p) closer than r at some step: i, j, the pair's
    first such step (index into the K) and the distance there. Candidates from a k-d tree of the first points:
    two plans that each stay within ρ of their first point are never closer than their gap there minus 2 ρ."""
    rho = np.max(np.linalg.norm(q - q[:, :1], axis=2), axis=1)
    pairs = cKDTree(q[:, 0]).query_pairs(r + 2 * float(rho.max(initial=0.0)), output_type="ndarray")
    a, b = pairs.T if len(pairs) else (np.zeros(0, int), np.zeros(0, int))
    xi = np.linalg.norm(q[a] - q[b], axis=2)  # (M, K), symmetric in the pair
    hit = xi < r
    near = hit.any(axis=1)
    a, b, xi, hit = a[near], b[near], xi[near], hit[near]
    kc = np.argmax(hit, axis=1)
    x = xi[np.arange(len(kc)), kc]
    return np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([kc, kc]), np.concatenate([x, x])


class QPDMPC:
    """`qp-dmpc`: soft on-demand collision rows (module docstring)."""

    name = "qp-dmpc"
    settings_tables = (QPSettings,)
    soft = True
    detour = False  # the deadlock rule of `nbsdmpc.planners.plans` (right-hand detours of stuck drones)

    def __init__(self, **overrides):
        self.overrides = overrides
        self.executor = None
        self.active_rows: np.ndarray = np.zeros(0, int)  # collision + obstacle rows each drone had in the last step

    # ---- the parts BVC overrides
    def row_layout(self, settings: QPSettings, n_agents: int, n_obstacles: int) -> tuple[int, tuple[int, ...]]:
        """Maximum rows (collision, then one per obstacle) and the slack of each row (one per row; none when hard)."""
        self.max_rows = min(settings.max_constraints, max(n_agents - 1, 1))
        rows = self.max_rows + n_obstacles
        return rows, tuple(range(rows)) if self.soft else ()

    def obstacle_rows(self, predictions: np.ndarray, tracks: np.ndarray) -> list[Rows]:
        """On demand: one tangent-plane row per obstacle that drone i's plan enters, at the first such step."""
        if not len(tracks):
            return [Rows.none()] * len(predictions)
        out = []
        for i in range(len(predictions)):
            delta = clearance_offsets(predictions[i, 1:], tracks, self.cylinder)  # (O, K, 3)
            dist = np.linalg.norm(delta, axis=2)
            hit = dist < self.obstacle_radius[:, None]
            rows = Rows.none()
            for o in np.flatnonzero(hit.any(axis=1)):
                h = int(np.argmax(hit[o]))  # first predicted violation (index into steps 1..K)
                d = delta[o, h]
                if dist[o, h] < 1e-6:  # the plan runs through the centre: push out along the current offset
                    d = clearance_offsets(predictions[i, 0], tracks[o:o + 1, h], self.cylinder[o:o + 1])[0]
                    d = d if np.linalg.norm(d) > 1e-6 else np.array([1.0, 0.0, 0.0])
                nu = d / np.linalg.norm(d)
                rows = rows + Rows(np.array([h + 1]), nu[None], np.array([nu @ tracks[o, h] + self.obstacle_radius[o]]),
                                   np.ones(1))
            out.append(rows)
        return out

    def formation_targets(self, predictions: np.ndarray, goals: np.ndarray) -> list[np.ndarray | None]:
        """Σ_{j ∈ F_i} (p̂_j + d_ij) at steps 1..K per drone (None when the formation term is off)."""
        if self.formation_neighbors == 0:
            return [None] * self.n
        here = predictions[:, 0]
        out = []
        for i in range(self.n):
            gap = np.linalg.norm(here - here[i], axis=1)
            gap[i] = np.inf
            js = np.argsort(gap, kind="stable")[: self.formation_neighbors]
            out.append((predictions[js, 1:] + goals[:, i][None] - goals[:, js].transpose(1, 0, 2)).sum(axis=0))
        return out

    def collision_rows(self, predictions: np.ndarray) -> list[Rows]:
        """On demand: one linearized row per neighbour in conflict, at that pair's first conflict step."""
        r, inv = self.radius, 1.0 / self.theta
        i, j, kc, xi = conflicts(predictions[:, 1:] * inv, r)
        order = np.lexsort((j, xi, kc, i))  # per drone: earliest conflicts first, then closest, then by index
        i, j, kc, xi = i[order], j[order], kc[order], xi[order]
        first = np.searchsorted(i, i)  # each drone's first row in the sorted list
        keep = np.arange(len(i)) - first < self.max_rows
        i, j, kc, x = i[keep], j[keep], kc[keep], np.maximum(xi[keep], 1e-9)
        d = predictions[i, kc + 1] - predictions[j, kc + 1]
        tiny = x < 1e-6  # same predicted point: push apart along the current offset
        d[tiny] = predictions[i[tiny], 0] - predictions[j[tiny], 0] + np.array([1e-3, 0.0, 0.0])
        x[tiny] = np.linalg.norm(d[tiny] * inv, axis=1)
        nu = d * inv**2 / x[:, None]
        rho = r - x + np.einsum("mk,mk->m", nu, predictions[i, kc + 1])
        bounds = np.searchsorted(i, np.arange(len(predictions) + 1))
        return [Rows(kc[a:b] + 1, nu[a:b], rho[a:b], x[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]

    def rows(self, k: int, predictions: np.ndarray) -> tuple[list[Rows], list[Rows]]:
        """Every drone's collision rows and obstacle rows in step k."""
        return self.collision_rows(predictions), self.obstacle_rows(predictions, obstacle_tracks(self.scenario, k, self.K))

    def checked(self, solutions: list[LocalSolution]) -> tuple[list[LocalSolution], int]:
        """The solutions to adopt and how many were rejected (none; the hard variant rejects unsafe ones)."""
        return solutions, 0

    def shortfall(self) -> tuple[int, float]:
        """Drones whose rows were relaxed this step and the largest separation given up (m): none here."""
        return 0, 0.0

    # ---- Planner protocol
    @staticmethod
    def read_settings(table: dict, where: str) -> QPSettings:
        """The settings of a [planner.qp-dmpc] (or -hard, bvc) table, checked."""
        return read_settings(QPSettings, table, where)

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        self.settings = settings = self.read_settings({**scenario.planner_settings(self.name), **self.overrides},
                                                      f"{scenario.source}: planner.{self.name}")
        self.close()
        self.scenario, self.reference = scenario, reference
        self.model = model = scenario.make_model()
        Prediction.of(model, scenario.horizon)  # InputError for a nonlinear model, before any worker starts
        self.refuse_unsupported(scenario)
        self.K, self.n = scenario.horizon, scenario.n_agents
        self.theta = np.array([1.0, 1.0, scenario.downwash])
        self.radius = scenario.d_safe * (1 + settings.margin)
        self.obstacle_radius = np.array([o.radius + settings.margin * scenario.d_safe for o in scenario.obstacles])
        self.cylinder = np.array([o.shape == "cylinder" for o in scenario.obstacles], bool)
        self.formation_neighbors = min(settings.max_constraints, self.n - 1) if scenario.q_formation > 0 else 0
        rows, slack_of_row = self.row_layout(settings, self.n, len(scenario.obstacles))
        shape = QPShape(model.name, scenario.dt, dict(model.limits), self.K, settings, rows, slack_of_row,
                        tuple(scenario.workspace_min), tuple(scenario.workspace_max), scenario.q_formation,
                        self.formation_neighbors, at_rest=not self.soft)
        self.shape = shape
        self.executor = make_executor(shape, settings.workers, self.n, settings.executor, settings.address)
        self.plans = Plans(model, self.K, scenario.starts[:, 2].copy(), at_rest=not self.soft)
        self.detours = Detours(self.n, self.K, scenario.d_safe, scenario.dt, reference)
        self.active_rows = np.zeros(self.n, int)
        self.active_obstacle_rows = np.zeros(self.n, int)

    def refuse_unsupported(self, scenario: Scenario) -> None:
        """One-line InputError for scenario features this planner does not model."""
        if scenario.beta > 0:
            raise InputError(f"{scenario.source}: cost.temporal: planner {self.name} has no temporal-alignment term; "
                             "expected 0")
        if scenario.faults.comm_loss > 0:
            raise InputError(f"{scenario.source}: faults.comm_loss: planner {self.name} does not model lost "
                             "messages; expected 0")

    def step(self, k: int, states: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        start = time.perf_counter()
        predictions = self.plans.shifted(states)
        times = (k + np.arange(1, self.K + 1)) * self.scenario.dt
        goals = self.reference.positions(times)  # (K, N, 3)
        if self.detour:
            self.detours.update(k, predictions[:, 0], self.plans.positions)
            goals = self.detours.apply(k, goals)
        collision, obstacle = self.rows(k, predictions)
        rows = [c + o for c, o in zip(collision, obstacle)]
        formation = self.formation_targets(predictions, goals)
        problems = [QPProblem(i, states[i], u_prev[i], goals[:, i], rows[i].steps, rows[i].normals, rows[i].rho,
                              rows[i].scale, formation=formation[i]) for i in range(self.n)]
        solutions, rejected = self.checked(self.executor.solve(problems))
        inputs, failures = self.plans.accept(states, solutions)
        self.active_rows = np.array([len(r.steps) for r in rows])
        self.active_obstacle_rows = np.array([len(r.steps) for r in obstacle])
        elapsed = time.perf_counter() - start
        solve_s = np.array([s.solve_time_s for s in solutions])
        infeasible, slack = self.shortfall()
        return inputs, StepInfo(elapsed, solve_s, failures, self.plans.positions.copy(), failed_solves=failures - rejected,
                                detours=self.detours.count(k) if self.detour else 0, rejected=rejected,
                                infeasible=infeasible, slack_m=slack)

    def set_reference(self, reference: Reference) -> None:
        """Follow `reference` from now on (a re-assignment after a dropout, faults.py)."""
        self.reference = self.detours.reference = reference

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()
            self.executor = None


class QPDMPCHard(QPDMPC):
    """`qp-dmpc-hard`: separating-plane rows between committed plans, no slack, plans end at rest
    (recursively feasible; module docstring). Solutions that miss a plane are rejected for the fallback."""

    name = "qp-dmpc-hard"
    soft = False
    detour = True

    def reset(self, scenario: Scenario, reference: Reference, rng: np.random.Generator) -> None:
        super().reset(scenario, reference, rng)
        self.scale = scaling(scenario.downwash)
        delta = chord_deviation(self.model.accel_bound, scenario.dt, scenario.downwash)
        self.required = self.radius / 2 + delta  # b: the half-gap each drone keeps (separation.py)
        self.obstacle_keep = self.obstacle_radius + chord_deviation(self.model.accel_bound, scenario.dt, 1.0)
        self.buffer = 1e-3 * scenario.d_safe  # the rows ask this much more: room for the solver's round-off
        self.reach = self.model.v_max * max(self.scale) * scenario.dt  # scaled distance flown per step, at most

    def row_layout(self, settings: QPSettings, n_agents: int, n_obstacles: int) -> tuple[int, tuple[int, ...]]:
        """2K - 1 rows per neighbour with planes (the `max_constraints` nearest) and per obstacle; no slack."""
        self.max_rows = min(settings.max_constraints, max(n_agents - 1, 1))
        return (self.max_rows + n_obstacles) * (2 * self.K - 1), ()

    def rows(self, k: int, predictions: np.ndarray) -> tuple[list[Rows], list[Rows]]:
        """The plane rows of every drone to its nearest neighbours and to every obstacle, from the committed
        plans `predictions` (N, K+1, 3) (separation.py)."""
        q = predictions * self.scale
        self.tree = cKDTree(q[:, 0])
        count = min(self.max_rows, self.n - 1)
        others = self.neighbours(q, count)
        owners = np.repeat(np.arange(self.n), count)
        plane = planes(predictions[owners], predictions[others.ravel()], self.scale, ahead=others.ravel() > owners)
        lower = plane.lower(self.required + self.buffer).reshape(self.n, count, self.K, 2)
        normal = (plane.normal * self.scale).reshape(self.n, count, self.K, 3)
        collision = [plane_rows(normal[i], lower[i]) for i in range(self.n)]
        self.miss = np.zeros(self.n)  # by how much each drone's committed plan misses r (m): its planes relaxed
        if len(owners):
            np.maximum.at(self.miss, owners, 2 * np.max(self.required - plane.half_gap, axis=1))
        if not self.scenario.obstacles:
            return collision, [Rows.none()] * self.n
        times = (k + np.arange(self.K + 1)) * self.scenario.dt
        tracks = np.array([o.at(times) for o in self.scenario.obstacles])  # (O, K+1, 3)
        metric = np.where(self.cylinder[:, None, None], np.array([1.0, 1.0, 0.0]), 1.0)  # (O, 1, 3)
        O = len(tracks)
        obstacle = []
        for i in range(self.n):
            plane = obstacle_planes(np.repeat(predictions[i][None], O, axis=0), tracks, metric)
            obstacle.append(plane_rows(plane.normal * metric, plane.lower(self.obstacle_keep + self.buffer)))
            self.miss[i] = max(self.miss[i], float(np.max(self.obstacle_keep[:, None] - plane.half_gap)))
        return collision, obstacle

    def shortfall(self) -> tuple[int, float]:
        """Drones whose committed plans missed r or an obstacle's R_o (a moving obstacle can reach a drone at
        rest): their planes were relaxed to the gap they had; the largest miss (m)."""
        return int(np.sum(self.miss > TOLERANCE_M)), float(self.miss.max(initial=0.0))

    def neighbours(self, q: np.ndarray, count: int) -> np.ndarray:
        """(N, count) each drone's neighbours with plane rows: of its 3 count nearest now, those whose committed
        plans (scaled, q) come closest over the horizon."""
        candidates = min(3 * count, self.n - 1)
        nearest = self.tree.query(q[:, 0], k=candidates + 1)[1].reshape(self.n, -1)
        out = np.zeros((self.n, count), int)
        for i, ids in enumerate(nearest):
            ids = ids[ids != i][:candidates]
            closest = np.min(np.linalg.norm(q[ids] - q[i], axis=2), axis=1)
            out[i] = ids[np.argsort(closest, kind="stable")[:count]]
        return out

    def checked(self, solutions: list[LocalSolution]) -> tuple[list[LocalSolution], int]:
        """Reject (success False) a solution that misses its plane to any drone it could reach, not only the
        `max_constraints` in its QP (the guard of `Fleet.safe`)."""
        ok = [s for s in solutions if s.success]
        if not ok:
            return solutions, 0
        agents = np.array([s.agent for s in ok])
        positions = np.stack([s.positions for s in ok])
        committed = self.plans.committed[1]
        departure = np.max(np.linalg.norm((positions - committed[agents]) * self.scale, axis=2), axis=1)
        radius = 2 * (self.required + departure) + 2 * self.reach * (self.K + 1)
        rows, others = near_pairs(self.tree, committed[agents, 0] * self.scale, radius, agents)
        worst = np.full(len(agents), np.inf)
        if len(rows):
            plane = planes(committed[agents[rows]], committed[others], self.scale, ahead=others > agents[rows])
            room = clearance(plane.normal, positions[rows], plane.lower(self.required), self.scale)
            np.minimum.at(worst, rows, room)
        unsafe = set(agents[worst < -TOLERANCE_M].tolist())
        return [replace(s, success=False, status="missed a plane") if s.agent in unsafe else s for s in solutions], \
            len(unsafe)


def plane_rows(normal: np.ndarray, lower: np.ndarray) -> Rows:
    """Rows ν . p(h) >= ρ of planes with normals (P, K, 3) (for positions, unscaled) and lower bounds (P, K, 2) at
    each interval's start and end: the end of every interval h (step h) and the start of every interval but the
    first (step h - 1; the first starts at the measured state)."""
    P, K = normal.shape[:2]
    steps = np.concatenate([np.arange(1, K + 1), np.arange(1, K)])
    nu = np.concatenate([normal, normal[:, 1:]], axis=1).reshape(-1, 3)
    rho = np.concatenate([lower[:, :, 1], lower[:, 1:, 0]], axis=1).reshape(-1)
    return Rows(np.tile(steps, P), nu, rho, np.ones(len(rho)))
