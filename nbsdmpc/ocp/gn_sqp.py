"""A second local solver for the NLP of ocp/local.py: condensed (single-shooting) Gauss-Newton SQP with DAQP.

The states are eliminated through the dynamics (with the drift carry), so the decision is the inputs U
alone: w(U) = (X(U), U). The cost J + P / sigma is a sum of squares ||r||^2 (ocp.formulate keeps the
residuals), so its Gauss-Newton Hessian needs first derivatives only. It is condensed from the
multiple-shooting one, which is block-sparse (each residual touches one stage):

    H = T' (2 Jw' Jw) T + eps I,   g = T' (2 Jw' r),   Jw = dr/dw,  T = dw/dU,

and each iteration solves the dense QP

    min_d  1/2 d' H d + g' d
    s.t.   u_lb - U <= d <= u_ub - U,   lb_c - c(U) <= C(U) d <= ub_c - c(U)

with c the input-rate rows (linear), the model's path constraints and the finite state bounds
(linearized), and with hard collision constraints the separating-plane rows (linear in the scaled
positions q, evaluated in numpy from q(U) and its Jacobian: `PlaneRows`); of these inequality rows the
QP holds a lazily generated working set (`_step`). It is solved by DAQP (or qpOASES) through
`casadi.conic`, built once per size. One CasADi Function returns H, g, c, C, q and its Jacobian in one
call; it and the QPs are called through CasADi's zero-copy buffers, so Python only runs the loop. A backtracking line search on the l1 merit J + P / sigma + mu ||violation||_1 globalizes
the step. The solve has converged when the full step is small (max |d| <= STEP_TOL) at a feasible point
(violation <= FEASIBILITY_TOL); otherwise it stops after `max_iter` iterations or a failed line search
with success False (the fleet then flies its documented fallback).

When compiled (`codegen`; "auto" compiles long runs, fleet.compiles) the two Functions are generated as
C and compiled once by the system compiler (`CC`, default gcc) with COMPILE_FLAGS, cached on disk by the
hash of the code and flags (NBSDMPC_CACHE, default ~/.cache/nbsdmpc). Measured for star_to_spiral's
unicycle problem (H = 20, 8 neighbours; 38 k instructions), one call of the QP-data Function: 124 us in
CasADi's virtual machine, 140 us compiled at -O0 (5 s), 29 us at -O1 (47 s to compile, nearly all of it
in GCC's dominator optimizations on one long function) and 27 us at -O1 -fno-tree-dominator-opts (12 s):
the flags used.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.buffered import Buffered
from nbsdmpc.ocp.local import Formulation, LocalProblem, LocalSolution, OCPShape, WarmStartedOCP, formulate
from nbsdmpc.ocp.separation import scaling

REGULARIZATION = 1e-6  # eps I keeps the Hessian positive definite (DAQP needs it) where an input has no effect
ARMIJO = 1e-4
MAX_BACKTRACKS = 12
STEP_TOL = 1e-4  # converged when the full step moves no input by more than this (m/s, rad/s, m/s^2)
FEASIBILITY_TOL = 1e-6  # largest summed violation of the rate, path and state rows of a success
QP_SOLVERS = ("daqp", "qpoases")
PLANE_BUDGET = 4  # x H: the plane rows a QP's working set holds at most (the nearest)
QP_ROWS_STEP = 10  # a QP is built for every this many rows: DAQP's cost grows with its rows, even unbounded ones
ACTIVE_TOL = 1e-9  # a rate, path or state row this close to a bound starts in the QP's working set
COMPILE_FLAGS = ("-O1", "-fno-tree-dominator-opts", "-fPIC", "-shared")  # docstring: 5x faster than -O0
PLANE_WINDOW = 0.1  # x d_safe: plane rows with less room than this to their bound enter the QP's working set


def condensed(form: Formulation, model: Model, shape: OCPShape) -> dict[str, ca.SX]:
    """The single-shooting pieces of a formulation as SX of (U, p): T = dw/dU and G T (H = T' G T + eps I,
    formed in numpy: the dense product costs the VM ~10x what BLAS does) and the GN gradient g,
    the constraint rows c with their Jacobian C and bounds, J, P, the violation and w(U)."""
    H, p = shape.horizon, form.params.symbols
    X = [p["x0"]]
    for h in range(H):
        X.append(ca.substitute(form.x_next[:, h], form.X[:, h], X[h]))
    U = ca.vec(form.U)
    w_of_U = ca.vertcat(*X, U)

    def on_U(expr: ca.SX) -> ca.SX:
        return ca.substitute(expr, form.w, w_of_U)

    r = ca.vertcat(form.r_J, ca.sqrt(p["sigma_inv"]) * form.r_P)
    Jw = ca.jacobian(r, form.w)
    T = ca.jacobian(w_of_U, U)
    gram = on_U(2 * ca.mtimes(Jw.T, Jw))  # block-diagonal: each residual touches one stage
    gradient = ca.mtimes(T.T, on_U(2 * ca.mtimes(Jw.T, r)))

    others = np.setdiff1d(np.arange(len(form.lbg)), np.concatenate([form.dynamics_rows, form.plane_rows]))
    xlb, xub = model.x_bounds
    bounded = np.flatnonzero(np.isfinite(xlb) | np.isfinite(xub))  # state rows with a bound (h >= 1)
    c = on_U(ca.vertcat(form.g[others.tolist()], *[form.X[bounded.tolist(), h] for h in range(1, H + 1)]))
    lbc = np.concatenate([form.lbg[others], np.tile(xlb[bounded], H)])
    ubc = np.concatenate([form.ubg[others], np.tile(xub[bounded], H)])
    violation = ca.sum1(ca.fmax(0, c - ubc) + ca.fmax(0, lbc - c)) if c.shape[0] else ca.SX(0)
    theta_inv = ca.DM([1.0, 1.0, 1.0 / shape.downwash])
    q = on_U(ca.vertcat(*[theta_inv * model.sym_position(form.X[:, h], p["altitude"]) for h in range(1, H + 1)]))
    return {"U": U, "T": ca.densify(T), "GT": ca.densify(ca.mtimes(gram, T)), "g": gradient, "c": c, "C": ca.densify(ca.jacobian(c, U)),
            "lbc": lbc, "ubc": ubc, "J": on_U(form.J), "P": on_U(form.P), "violation": violation, "w": w_of_U,
            "q": q, "Q": ca.densify(ca.jacobian(q, U))}


class PlaneRows:
    """The separating-plane rows of one problem, n . q(t) >= lower, with q the scaled positions q(t),
    t = 1..H (3 H,): they change with every problem while the rest of the QP does not, so they are evaluated
    in numpy from q(U) and its Jacobian, and only a working set of them enters the QP. Rows that no plan can
    bring within `window` of their bound (the drone cannot reach them within the horizon: Model.reach) are
    dropped when the problem is set; they would never enter the working set nor be violated."""

    def __init__(self, model: Model, horizon: int, neighbors: int, downwash: float, window: float):
        H, M = horizon, neighbors
        self.model, self.H, self.window = model, H, window
        self.theta_inv = scaling(downwash)
        m, h = np.meshgrid(np.arange(M), np.arange(H), indexing="ij")
        # interval h ends at t = h + 1 (lower row 1) and, for h >= 1, starts at t = h (row 0; h = 0 starts at x0)
        pair = np.concatenate([(m * H + h).ravel(), (m * H + h)[:, 1:].ravel()])  # into the (M H) planes
        self.all_t = np.concatenate([h.ravel() + 1, h[:, 1:].ravel()]) - 1  # into the H positions
        self.lower_index = pair * 2 + np.concatenate([np.ones(M * H, int), np.zeros(M * (H - 1), int)])
        self.pair = pair
        self.flat = pair * H + self.all_t  # into the (M H, H) table of plane x position
        self._kept: dict[int, tuple[tuple, np.ndarray, np.ndarray]] = {}  # agent: (its data, G, lower)
        self.set(None)

    def set(self, prob: LocalProblem | None) -> None:
        """Take the planes of `prob` (none: no rows), keeping the rows that can bind as G q >= lower. The rows
        of the agent's last problem are reused when its planes and start are the same (bargaining solves of
        one control step)."""
        if prob is None or prob.plane_normal is None:
            self.G, self.lower = np.zeros((0, 3 * self.H)), np.zeros(0)
            return
        data = tuple(None if a is None else np.array(a, float)  # copies: the caller may reuse its buffers
                     for a in (prob.x0, prob.altitude, prob.drift, prob.plane_normal, prob.plane_lower))
        last = self._kept.get(prob.agent)
        if last is not None and all(_equal(a, b) for a, b in zip(data, last[0])):
            self.G, self.lower = last[1], last[2]
            return
        self._select(prob)
        self._kept[prob.agent] = (data, self.G, self.lower)

    def _select(self, prob: LocalProblem) -> None:
        """The rows of `prob` some plan can bring within `window` of their bound (class docstring)."""
        normal = np.asarray(prob.plane_normal, float).reshape(-1, 3)  # (M H, 3) by plane
        lower = np.ravel(prob.plane_lower)[self.lower_index]
        centre, radius = self.model.reach(prob.x0, prob.altitude, self.H)
        if prob.drift is not None:  # the drift carry moves every sample by drift dt per interval (not a fixed z)
            drift = np.asarray(prob.drift, float) * ([1.0, 1.0, 0.0] if self.model.planar else 1.0)
            centre = centre + np.outer(self.model.dt * np.arange(1, self.H + 1), drift)
        radius = radius * self.theta_inv.max() * (1 + 1e-9) + 1e-9
        size = np.sqrt(np.einsum("ij,ij->i", normal, normal))
        least = (normal @ (centre * self.theta_inv).T - size[:, None] * radius).ravel()[self.flat] - lower
        keep = np.flatnonzero(least < self.window)
        self.G = np.zeros((len(keep), self.H, 3))
        self.G[np.arange(len(keep)), self.all_t[keep]] = normal[self.pair[keep]]
        self.G, self.lower = self.G.reshape(len(keep), 3 * self.H), lower[keep]

    def room(self, q: np.ndarray) -> np.ndarray:
        """(R,) n . q(t) - lower of the kept rows for scaled positions q (3 H,)."""
        return self.G @ q - self.lower

    def violation(self, q: np.ndarray) -> float:
        return float(np.maximum(0.0, -self.room(q)).sum())

    def jacobian(self, rows: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """(len(rows), n_U) the rows' gradients from the dense Jacobian Q (3 H x n_U, column-major) of q."""
        return self.G[rows] @ Q.reshape(-1, self.G.shape[1]).T


def _equal(a, b) -> bool:
    """Whether two pieces of problem data (arrays, numbers or None) are the same."""
    if a is None or b is None:
        return a is b
    return np.array_equal(a, b)


def compiler() -> str | None:
    """The C compiler codegen uses (CC, default gcc), or None when there is none."""
    return shutil.which(os.environ.get("CC", "gcc"))


def compiled(function: ca.Function) -> ca.Function:
    """`function` as generated C, compiled once into a shared library cached by the code's hash."""
    generator = ca.CodeGenerator(f"{function.name()}.c")
    generator.add(function)
    code = generator.dump()
    digest = hashlib.sha256((" ".join(COMPILE_FLAGS) + code).encode()).hexdigest()[:20]
    cache = Path(os.environ.get("NBSDMPC_CACHE", Path.home() / ".cache" / "nbsdmpc"))
    cache.mkdir(parents=True, exist_ok=True)
    library = cache / f"{function.name()}_{digest}.so"
    with open(cache / f"{library.name}.lock", "w") as lock:  # one compile per library, however many workers
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not library.exists():
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                source = Path(tmp) / f"{function.name()}.c"
                source.write_text(code)
                subprocess.run([compiler() or "gcc", *COMPILE_FLAGS, str(source), "-o",
                                str(Path(tmp) / library.name)], check=True, capture_output=True)
                os.replace(Path(tmp) / library.name, library)
    return ca.external(function.name(), str(library))


class DenseQP:
    """A dense QP of fixed size, built once: its solver (through the zero-copy buffers) and its row data."""

    def __init__(self, qp_solver: str, n_u: int, rows: int, opts: dict):
        self.A = np.zeros((rows, n_u), order="F")  # column-major, as the solver's buffer
        self.lba, self.uba = np.full(rows, -np.inf), np.full(rows, np.inf)
        self.solver = Buffered(ca.conic(f"gn_qp_{rows}", qp_solver, {"h": ca.Sparsity.dense(n_u, n_u),
                                                                     "a": ca.Sparsity.dense(rows, n_u)}, opts))


class GaussNewtonSQP(WarmStartedOCP):
    """The local NLP of one agent solved by condensed Gauss-Newton SQP (module docstring); same interface
    and warm starts as ocp.LocalOCP (primal only: it keeps no multipliers)."""

    duals = False

    def __init__(self, model: Model, shape: OCPShape, qp_solver: str = "daqp"):
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver: expected one of {', '.join(QP_SOLVERS)}, got {qp_solver!r}")
        form = formulate(model, shape)
        super().__init__(model, shape, form)
        pieces = condensed(form, model, shape)
        U, p = pieces["U"], form.p
        self.nU = U.shape[0]
        self.lbc, self.ubc = pieces["lbc"], pieces["ubc"]
        self.lbu, self.ubu = form.lbw[-self.nU:], form.ubw[-self.nU:]
        build = compiled if shape.codegen else (lambda f: f)
        names = ("T", "GT", "g", "c", "C", "q", "Q")
        self.qp_data = Buffered(build(ca.Function("gn_qp_data", [U, p], [pieces[n] for n in names], ["U", "p"], names)))
        names = ("J", "P", "violation", "w", "q")
        self.evaluate = Buffered(build(ca.Function("gn_evaluate", [U, p], [pieces[n] for n in names], ["U", "p"],
                                                   names)))
        opts = {"error_on_fail": True, "verbose": False}
        if qp_solver == "qpoases":
            opts.update(printLevel="none", sparse=False)
        self.n_fixed = len(self.lbc)
        self.budget = PLANE_BUDGET * shape.horizon if shape.hard else 0  # plane rows at most
        self.rows = self.n_fixed + self.budget  # of the largest QP
        self.qps = {k: DenseQP(qp_solver, self.nU, k, opts) for k in [*range(0, self.rows, QP_ROWS_STEP), self.rows]}
        self.window = PLANE_WINDOW * shape.d_safe
        self.planes = PlaneRows(model, shape.horizon, form.params.Mp, shape.downwash, self.window)  # of this problem

    def _step(self, data: dict[str, np.ndarray], U: np.ndarray) -> tuple[np.ndarray, dict, np.ndarray]:
        """The QP step from U (step, solver stats, multipliers of the rows). The QP holds a working set of the
        inequality rows, generated lazily: the equality rows, the rate, path and state rows at (or past)
        their bounds and the plane rows with less room than `window`; then, solve by solve, every row the
        step breaks (linearized) until it breaks none (at most `budget` plane rows, the nearest). DAQP's cost
        grows with its rows, even unbounded ones, and most rows are far from binding: the QP over the working
        set has the full QP's solution once the set holds its active rows."""
        c, lo, hi = data["c"], self.lbc, self.ubc
        C = data["C"].reshape(self.nU, self.n_fixed).T
        fixed = np.flatnonzero((lo == hi) | (c - lo <= ACTIVE_TOL) | (hi - c <= ACTIVE_TOL))
        room = self.planes.room(data["q"]) if self.budget else np.zeros(0)
        planes = np.flatnonzero(room < self.window)
        Q = data["Q"].reshape(self.nU, -1).T if self.budget else None
        while True:
            if len(planes) > self.budget:
                planes = planes[np.argpartition(room[planes], self.budget - 1)[: self.budget]]
            d, stats, lam = self._solve_qp(data, U, C, fixed, planes, room)
            if not stats.get("success", False):
                return d, stats, lam
            moved = c + C @ d
            broken = (moved < lo - FEASIBILITY_TOL) | (moved > hi + FEASIBILITY_TOL)
            broken[fixed] = False
            more = np.zeros(0, int)
            if self.budget and len(planes) < self.budget:
                crossed = room + self.planes.G @ (Q @ d) < -FEASIBILITY_TOL
                crossed[planes] = False
                more = np.flatnonzero(crossed)
            if not broken.any() and not len(more):
                return d, stats, lam
            fixed, planes = np.concatenate([fixed, np.flatnonzero(broken)]), np.concatenate([planes, more])

    def _solve_qp(self, data: dict[str, np.ndarray], U: np.ndarray, C: np.ndarray, fixed: np.ndarray,
                  planes: np.ndarray, room: np.ndarray) -> tuple[np.ndarray, dict, np.ndarray]:
        """The smallest QP that holds the rows `fixed` of c and the plane rows `planes`, solved."""
        nf, c = len(fixed), data["c"]
        qp = self.qps[min(-(-(nf + len(planes)) // QP_ROWS_STEP) * QP_ROWS_STEP, self.rows)]
        qp.A[:nf] = C[fixed]
        qp.lba[:nf], qp.uba[:nf] = self.lbc[fixed] - c[fixed], self.ubc[fixed] - c[fixed]
        k = nf + len(planes)
        if len(planes):
            qp.A[nf:k] = self.planes.jacobian(planes, data["Q"])
            qp.lba[nf:k], qp.uba[nf:k] = -room[planes], np.inf
        qp.A[k:], qp.lba[k:], qp.uba[k:] = 0.0, -np.inf, np.inf
        lbx, ubx = self.lbu - U, self.ubu - U
        try:  # the solver raises when it fails (error_on_fail): reading its stats every solve cost ~4 % of a run
            out = qp.solver(h=data["H"].ravel(), g=data["g"], a=qp.A.ravel(order="F"), lbx=lbx, ubx=ubx,
                            lba=qp.lba, uba=qp.uba)
        except RuntimeError:
            stats = qp.solver.stats()
            if stats.get("success", True):  # not the QP's failure: CasADi could not run it (a failed solve, _run)
                raise
            return np.zeros(self.nU), stats, np.zeros(k)
        return out["x"].copy(), {"success": True}, out["lam_a"]

    def _run(self, prob: LocalProblem, pvec: np.ndarray,
             guess: dict[str, np.ndarray]) -> tuple[LocalSolution, dict[str, np.ndarray]]:
        start = time.perf_counter()
        if self.budget:
            self.planes.set(prob)
        U = np.clip(np.asarray(guess["x"][-self.nU:], float), self.lbu, self.ubu)
        try:
            U, converged, status, iterations = self._iterate(U, pvec, prob.sigma_inv, prob.max_iter)
        except RuntimeError as exc:  # CasADi raises when a Function or the QP cannot run: a failed solve
            converged, status, iterations = False, f"error: {str(exc).splitlines()[0][:80]}", 0
        U = np.clip(U, self.lbu, self.ubu)  # the QP keeps the box only to its tolerance
        out = self.evaluate(U=U, p=pvec)
        w = out["w"].copy()
        success = converged and bool(np.all(np.isfinite(w)))
        solution = self._solution(prob, pvec, w, success, status, time.perf_counter() - start, iterations,
                                  (float(out["J"][0]), float(out["P"][0])))
        return solution, {"x": w, "lam_x": np.zeros(self.nw), "lam_g": np.zeros(len(self.lbg))}

    def _hessian(self, data: dict[str, np.ndarray]) -> np.ndarray:
        """(n_U, n_U) the Gauss-Newton Hessian T' (G T) + eps I from the Function's column-major pieces."""
        n = self.nU
        T, GT = data["T"].reshape(n, -1), data["GT"].reshape(n, -1)  # transposed: (n_U, n_w)
        H = T @ GT.T
        H.flat[:: n + 1] += REGULARIZATION
        return H

    def _merit(self, U: np.ndarray, pvec: np.ndarray, sigma_inv: float) -> tuple[float, float]:
        """The true objective J + P / sigma at U and the constraint violation."""
        out = self.evaluate(U=U, p=pvec)
        violation = float(out["violation"][0]) + (self.planes.violation(out["q"]) if self.budget else 0.0)
        return float(out["J"][0] + sigma_inv * out["P"][0]), violation

    def _iterate(self, U: np.ndarray, pvec: np.ndarray, sigma_inv: float,
                 budget: int = 0) -> tuple[np.ndarray, bool, str, int]:
        """Gauss-Newton SQP iterations from U: (U, converged and feasible, status, iterations).

        Converged: the full step is below STEP_TOL, or, at a feasible point, the QP model predicts a
        decrease below tol (1 + |f|) (Gauss-Newton converges only linearly where residuals stay large).
        With hard collision rows (`shape.hard`) a solve that does not converge returns its best feasible
        iterate instead of failing: the start (the committed plan) is feasible, so a safe plan no worse
        than it always exists. So does a solve given an iteration `budget` (an inexact best response in
        the bargaining), which stops after that many iterations."""
        mu, n = 1.0, self.nU
        f, viol = self._merit(U, pvec, sigma_inv)
        keep_best = self.shape.hard or budget > 0
        best = (U, f) if keep_best and viol <= FEASIBILITY_TOL else None
        status = "maximum iterations"
        for it in range(1, (budget or self.shape.max_iter) + 1):
            data = dict(self.qp_data(U=U, p=pvec))  # a view of the buffers, plus H
            data["H"] = self._hessian(data)
            d, stats, lam = self._step(data, U)
            if not stats.get("success", False):
                status = f"QP failed: {stats.get('return_status', '')}"
                break
            predicted = -float(data["g"] @ d + 0.5 * d @ data["H"] @ d)
            small = float(np.max(np.abs(d))) <= STEP_TOL or (
                predicted <= self.shape.tol * (1 + abs(f)) and viol <= FEASIBILITY_TOL)
            if lam.size:
                mu = max(mu, 2.0 * float(np.max(np.abs(lam))))
            slope = min(float(data["g"] @ d) - mu * viol, 0.0)
            alpha, f_new, viol_new = self._line_search(U, d, f + mu * viol, slope, mu, pvec, sigma_inv)
            if alpha > 0:
                U, f, viol = U + alpha * d, f_new, viol_new
                if best is not None and viol <= FEASIBILITY_TOL and f <= best[1]:
                    best = (U, f)
            if small or alpha == 0:
                feasible = viol <= FEASIBILITY_TOL
                if small and feasible:
                    return U, True, "converged", it
                status = "infeasible" if small else "line search failed"
                break
        if best is not None:
            return best[0], True, f"best feasible iterate ({status})", it
        return U, False, status, it

    def _line_search(self, U: np.ndarray, d: np.ndarray, merit: float, slope: float, mu: float,
                     pvec: np.ndarray, sigma_inv: float) -> tuple[float, float, float]:
        """Backtracking (Armijo) on the l1 merit from U along d: the step length (0 when none is accepted)
        and the objective and violation there."""
        alpha = 1.0
        for _ in range(MAX_BACKTRACKS):
            f, viol = self._merit(U + alpha * d, pvec, sigma_inv)
            if f + mu * viol <= merit + ARMIJO * alpha * slope:
                return alpha, f, viol
            alpha *= 0.5
        return 0.0, f, viol
