"""The centralized Nash bargaining problem of one control step (seed 003's NBS as one Ipopt NLP).

    max_U  sum_{i in B} log(d_i - Jhat_i(U))
    s.t.   every drone's dynamics, input box, rate and turn limits (the local OCP's constraints),
           Jhat_j(U) <= d_j (1 + 1e-6) for the drones j not in B,

over all drones' inputs at once. Jhat_i(U) = J_i + P_i / sigma is the local cost of NBS-DMPC with its
neighbours' positions taken from U itself, over the same neighbour sets, obstacles and workspace
(`JointCosts`); the neighbours are not shifted by the right-hand rule (a tie-break of the distributed
solver, not part of the bargaining problem). B are the bargaining players: the drones with a positive
penalty at the disagreement point d. A drone without one already flies its own optimum, cannot gain,
and would make the product zero; it may not lose either. log(d_i - Jhat_i) is written with a slack
s_i = d_i - Jhat_i >= `GAIN_FLOOR`, which Ipopt keeps inside its bounds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.local import SUCCESS_STATUSES, LocalProblem, OCPShape, formulate

GAIN_FLOOR = 1e-9


@dataclass(frozen=True)
class NBSResult:
    """The centralized NBS of one step: its plans and every drone's costs there."""

    success: bool
    status: str
    states: np.ndarray  # (N, H+1, nx)
    inputs: np.ndarray  # (N, H, nu)
    J: np.ndarray  # (N,)
    P: np.ndarray  # (N,)
    Jhat: np.ndarray  # (N,)
    log_product: float  # sum over the players of log(d_i - Jhat_i)
    solve_time_s: float


class JointCosts:
    """J_i and P_i of every drone for a joint profile, each drone's neighbours taken from the profile."""

    def __init__(self, model: Model, shape: OCPShape, problems: list[LocalProblem], neighbors: list[np.ndarray]):
        form = formulate(model, shape)
        self.model, self.shape, self.problems = model, shape, problems
        self.n, self.nx, self.nu, self.H = len(problems), model.nx, model.nu, shape.horizon
        self.nw = form.w.shape[0]
        costs = ca.Function("costs", [form.w, form.p], [form.J, form.P])
        path = ca.Function("constraints", [form.w, form.p], [form.g])
        W = [ca.SX.sym(f"w{i}", self.nw) for i in range(self.n)]
        tracks = [self._track(w, prob.altitude) for w, prob in zip(W, problems)]
        offset = form.params.sizes
        start = sum(offset[k] for k in ("x0", "u_prev", "altitude", "p_ref"))
        J, P, g = [], [], []
        for i, prob in enumerate(problems):
            numeric = ca.DM(form.params.pack(prob))
            slots = [tracks[j] for j in neighbors[i]]
            slots += [ca.DM.zeros(3 * self.H)] * (shape.max_neighbors - len(slots))
            p = ca.vertcat(numeric[:start], *slots, numeric[start + 3 * self.H * shape.max_neighbors:])
            Ji, Pi = costs(W[i], p)
            J.append(Ji)
            P.append(Pi)
            g.append(path(W[i], numeric))
        self.w = ca.vertcat(*W)
        self.J, self.P, self.g = ca.vertcat(*J), ca.vertcat(*P), ca.vertcat(*g)
        self.lbg, self.ubg = np.tile(form.lbg, self.n), np.tile(form.ubg, self.n)
        self.lbw, self.ubw = np.tile(form.lbw, self.n), np.tile(form.ubw, self.n)
        self.function = ca.Function("joint_costs", [self.w], [self.J, self.P])

    def _track(self, w: ca.SX, altitude: float) -> ca.SX:
        """Positions at h = 1..H as the 3 x H column-major block of the neighbour parameter."""
        X = ca.reshape(w[: self.nx * (self.H + 1)], self.nx, self.H + 1)
        return ca.vertcat(*[self.model.sym_position(X[:, h], altitude) for h in range(1, self.H + 1)])

    def pack(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """The joint decision vector of (N, H+1, nx) states and (N, H, nu) inputs."""
        return np.concatenate([np.concatenate([s.ravel(), u.ravel()]) for s, u in zip(states, inputs)])

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        blocks = np.asarray(w).reshape(self.n, self.nw)
        cut = self.nx * (self.H + 1)
        return (blocks[:, :cut].reshape(self.n, self.H + 1, self.nx),
                blocks[:, cut:].reshape(self.n, self.H, self.nu))

    def __call__(self, states: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, P) of every drone for the profile."""
        J, P = self.function(self.pack(states, inputs))
        return np.asarray(J).ravel(), np.asarray(P).ravel()


def players(P_disagreement: np.ndarray, threshold: float = 1e-9) -> np.ndarray:
    """The bargaining players B: the drones with a positive penalty at the disagreement point."""
    return np.flatnonzero(P_disagreement > threshold)


def solve(costs: JointCosts, d: np.ndarray, sigma_inv: float, B: np.ndarray, states0: np.ndarray,
          inputs0: np.ndarray, max_iter: int = 1000) -> NBSResult:
    """The centralized NBS (module docstring) from the initial guess (states0, inputs0)."""
    n = costs.n
    others = np.setdiff1d(np.arange(n), B)
    jhat = costs.J + sigma_inv * costs.P
    s = ca.SX.sym("s", len(B))
    B_idx, O_idx = B.tolist(), others.tolist()
    g = [costs.g]
    lbg, ubg = [costs.lbg], [costs.ubg]
    if len(B):
        g.append(s - (ca.DM(d[B]) - jhat[B_idx]))
        lbg.append(np.zeros(len(B)))
        ubg.append(np.zeros(len(B)))
    if len(others):
        g.append(jhat[O_idx] - ca.DM(d[others]))
        lbg.append(np.full(len(others), -np.inf))
        ubg.append(1e-6 * np.maximum(1.0, np.abs(d[others])))
    nlp = {"x": ca.vertcat(costs.w, s), "f": -ca.sum1(ca.log(s)) if len(B) else ca.sum1(jhat), "g": ca.vertcat(*g)}
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-8, "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("central_nbs", "ipopt", nlp, opts)
    w0 = costs.pack(states0, inputs0)
    J0, P0 = costs(states0, inputs0)
    gain0 = d[B] - (J0 + sigma_inv * P0)[B]
    s0 = np.maximum(gain0, 1e-3 * np.maximum(1.0, np.abs(d[B])))
    start = time.perf_counter()
    sol = solver(x0=np.concatenate([w0, s0]), lbx=np.concatenate([costs.lbw, np.full(len(B), GAIN_FLOOR)]),
                 ubx=np.concatenate([costs.ubw, np.full(len(B), np.inf)]),
                 lbg=np.concatenate(lbg), ubg=np.concatenate(ubg))
    elapsed = time.perf_counter() - start
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    x = np.asarray(sol["x"]).ravel()
    states, inputs = costs.unpack(x[: n * costs.nw])
    J, P = costs(states, inputs)
    Jhat = J + sigma_inv * P
    success = (bool(stats.get("success")) or status in SUCCESS_STATUSES) and bool(np.all(np.isfinite(x)))
    return NBSResult(success, status, states, inputs, J, P, Jhat, log_product(d, Jhat, B), elapsed)


def log_product(d: np.ndarray, jhat: np.ndarray, B: np.ndarray) -> float:
    """sum_{i in B} log(d_i - Jhat_i); -inf when a player does not gain."""
    gain = d[B] - jhat[B]
    return float(np.sum(np.log(gain))) if np.all(gain > 0) else -np.inf
