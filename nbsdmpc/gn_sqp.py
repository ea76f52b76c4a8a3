"""A second local solver for the NLP of ocp.py: condensed (single-shooting) Gauss-Newton SQP with DAQP.

The states are eliminated through the dynamics (with the drift carry), so the decision is the inputs U
alone: w(U) = (X(U), U). The cost J + P / sigma is a sum of squares ||r||^2 (ocp.formulate keeps the
residuals), so its Gauss-Newton Hessian needs first derivatives only. It is condensed from the
multiple-shooting one, which is block-sparse (each residual touches one stage):

    H = T' (2 Jw' Jw) T + eps I,   g = T' (2 Jw' r),   Jw = dr/dw,  T = dw/dU,

and each iteration solves the dense QP

    min_d  1/2 d' H d + g' d
    s.t.   u_lb - U <= d <= u_ub - U,   lb_c - c(U) <= C(U) d <= ub_c - c(U)

with c the input-rate rows (linear), the model's path constraints and the finite state bounds
(linearized), by DAQP (or qpOASES) through `casadi.conic`, built once. One CasADi Function returns
H, g, c and C in one call; it and the QP are called through CasADi's zero-copy buffers, so Python only
runs the loop. A backtracking line search on the l1 merit J + P / sigma + mu ||violation||_1 globalizes
the step. The solve has converged when the full step is small (max |d| <= STEP_TOL) at a feasible point
(violation <= FEASIBILITY_TOL); otherwise it stops after `max_iter` iterations or a failed line search
with success False (the fleet then flies its documented fallback).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from .models import Model
from .ocp import Formulation, LocalProblem, LocalSolution, OCPShape, WarmStartedOCP, formulate

REGULARIZATION = 1e-6  # eps I keeps the Hessian positive definite (DAQP needs it) where an input has no effect
ARMIJO = 1e-4
MAX_BACKTRACKS = 12
STEP_TOL = 1e-4  # converged when the full step moves no input by more than this (m/s, rad/s, m/s^2)
FEASIBILITY_TOL = 1e-6  # largest summed violation of the rate, path and state rows of a success
QP_SOLVERS = ("daqp", "qpoases")


def condensed(form: Formulation, model: Model, shape: OCPShape) -> dict[str, ca.SX]:
    """The single-shooting pieces of a formulation as SX of (U, p): the GN Hessian H and gradient g,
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
    hessian = ca.mtimes(T.T, ca.mtimes(on_U(2 * ca.mtimes(Jw.T, Jw)), T)) + REGULARIZATION * ca.SX.eye(U.shape[0])
    gradient = ca.mtimes(T.T, on_U(2 * ca.mtimes(Jw.T, r)))

    others = np.setdiff1d(np.arange(len(form.lbg)), form.dynamics_rows)
    xlb, xub = model.x_bounds
    bounded = np.flatnonzero(np.isfinite(xlb) | np.isfinite(xub))  # state rows with a bound (h >= 1)
    c = on_U(ca.vertcat(form.g[others.tolist()], *[form.X[bounded.tolist(), h] for h in range(1, H + 1)]))
    lbc = np.concatenate([form.lbg[others], np.tile(xlb[bounded], H)])
    ubc = np.concatenate([form.ubg[others], np.tile(xub[bounded], H)])
    violation = ca.sum1(ca.fmax(0, c - ubc) + ca.fmax(0, lbc - c)) if c.shape[0] else ca.SX(0)
    return {"U": U, "H": ca.densify(hessian), "g": gradient, "c": c, "C": ca.jacobian(c, U), "lbc": lbc,
            "ubc": ubc, "J": on_U(form.J), "P": on_U(form.P), "violation": violation, "w": w_of_U}


class Buffered:
    """A CasADi Function called through its zero-copy buffer: inputs and outputs are fixed numpy arrays
    (nonzeros, column-major), which saves the ~0.1 ms of a Python call per evaluation."""

    def __init__(self, function: ca.Function):
        self.function = function
        self.buffer, self.trigger = function.buffer()
        self.args = {n: np.zeros(function.nnz_in(i)) for i, n in enumerate(function.name_in())}
        self.res = {n: np.zeros(function.nnz_out(i)) for i, n in enumerate(function.name_out())}
        for i, a in enumerate(self.args.values()):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res.values()):
            self.buffer.set_res(i, memoryview(a))

    def __call__(self, **args: np.ndarray) -> dict[str, np.ndarray]:
        for name, value in args.items():
            self.args[name][:] = value
        self.trigger()
        return self.res

    def stats(self) -> dict:
        return self.buffer.stats()


class GaussNewtonSQP(WarmStartedOCP):
    """The local NLP of one agent solved by condensed Gauss-Newton SQP (module docstring); same interface
    and warm starts as ocp.LocalOCP."""

    def __init__(self, model: Model, shape: OCPShape, qp_solver: str = "daqp"):
        form = formulate(model, shape)
        super().__init__(model, shape, form)
        pieces = condensed(form, model, shape)
        U, p = pieces["U"], form.p
        self.nU = U.shape[0]
        self.lbc, self.ubc = pieces["lbc"], pieces["ubc"]
        self.lbu, self.ubu = form.lbw[-self.nU:], form.ubw[-self.nU:]
        names = ("H", "g", "c", "C")
        self.qp_data = Buffered(ca.Function("gn_qp_data", [U, p], [pieces[n] for n in names], ["U", "p"], names))
        names = ("J", "P", "violation", "w")
        self.evaluate = Buffered(ca.Function("gn_evaluate", [U, p], [pieces[n] for n in names], ["U", "p"], names))
        opts = {"error_on_fail": False, "verbose": False}
        if qp_solver == "qpoases":
            opts.update(printLevel="none", sparse=False)
        sparsity = {"h": ca.Sparsity.dense(self.nU, self.nU), "a": pieces["C"].sparsity()}
        self.qp = Buffered(ca.conic("gn_qp", qp_solver, sparsity, opts))

    def _run(self, prob: LocalProblem, pvec: np.ndarray,
             guess: dict[str, np.ndarray]) -> tuple[LocalSolution, dict[str, np.ndarray]]:
        start = time.perf_counter()
        U = np.clip(np.asarray(guess["x"][-self.nU:], float), self.lbu, self.ubu)
        try:
            U, converged, status, iterations = self._iterate(U, pvec, prob.sigma_inv)
        except RuntimeError as exc:  # CasADi raises when a Function or the QP cannot run: a failed solve
            converged, status, iterations = False, f"error: {str(exc).splitlines()[0][:80]}", 0
        out = self.evaluate(U=U, p=pvec)
        w = out["w"].copy()
        success = converged and bool(np.all(np.isfinite(w)))
        solution = self._solution(prob, pvec, w, success, status, time.perf_counter() - start, iterations,
                                  (float(out["J"][0]), float(out["P"][0])))
        return solution, {"x": w, "lam_x": np.zeros(self.nw), "lam_g": np.zeros(len(self.lbg))}

    def _merit(self, U: np.ndarray, pvec: np.ndarray, sigma_inv: float) -> tuple[float, float]:
        """The true objective J + P / sigma at U and the constraint violation."""
        out = self.evaluate(U=U, p=pvec)
        return float(out["J"][0] + sigma_inv * out["P"][0]), float(out["violation"][0])

    def _iterate(self, U: np.ndarray, pvec: np.ndarray, sigma_inv: float) -> tuple[np.ndarray, bool, str, int]:
        """Gauss-Newton SQP iterations from U: (U, converged and feasible, status, iterations)."""
        mu = 1.0
        f, viol = self._merit(U, pvec, sigma_inv)
        for it in range(1, self.shape.max_iter + 1):
            data = self.qp_data(U=U, p=pvec)
            c = data["c"]
            out = self.qp(h=data["H"], g=data["g"], a=data["C"], lbx=self.lbu - U, ubx=self.ubu - U,
                          lba=self.lbc - c, uba=self.ubc - c)
            if not self.qp.stats().get("success", False):
                return U, False, f"QP failed: {self.qp.stats().get('return_status', '')}", it
            d = out["x"].copy()
            step = float(np.max(np.abs(d)))
            if step <= STEP_TOL:
                U = U + d
                viol = self._merit(U, pvec, sigma_inv)[1]
                return U, viol <= FEASIBILITY_TOL, "converged" if viol <= FEASIBILITY_TOL else "infeasible", it
            if out["lam_a"].size:
                mu = max(mu, 2.0 * float(np.max(np.abs(out["lam_a"]))))
            slope = min(float(data["g"] @ d) - mu * viol, 0.0)
            merit, alpha = f + mu * viol, 1.0
            for _ in range(MAX_BACKTRACKS):
                f_new, viol_new = self._merit(U + alpha * d, pvec, sigma_inv)
                if f_new + mu * viol_new <= merit + ARMIJO * alpha * slope:
                    break
                alpha *= 0.5
            else:
                return U, False, "line search failed", it
            U, f, viol = U + alpha * d, f_new, viol_new
        return U, False, "maximum iterations", self.shape.max_iter
