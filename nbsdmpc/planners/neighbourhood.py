"""Neighbourhood bargaining (`mode = "schwarz"`): the Nash bargaining problem of one drone's neighbourhood.

Best responses move one drone at a time; in a knot, where nobody can make room before its neighbours do,
each iteration's step is small (measured: `antipodal_circle` N = 20 stays 1-10 short of the NBS's
log-product after 10 iterations, docs/planners.md). Here the drones near drone c bargain jointly:

    max over the plans of the block B_c    sum_{j in A_c, j a player} log(d_j - Jhat_j)
    s.t. every member's local OCP constraints (dynamics, limits, its separating planes and box),
         Jhat_j <= d_j for the drones of A_c that are not players,

with A_c the drones whose costs the block's plans enter (the members and every drone with a member among
its neighbours); every other plan is a parameter. One bargaining iteration solves the block of every
player in turn, each from the profile the last one left: a multiplicative overlapping Schwarz method
(block Gauss-Seidel with overlapping blocks, Lions 1988) on the Nash log-product. Each block is the NBS
of a neighbourhood game in which nobody is worse off than at d, and every member keeps its own planes, so
the profile stays individually rational and safe by the same construction as a single drone's plan.

The block NLP is an MX graph over the one drone's SX cost, constraint and track Functions (built once per
planner), so building one costs a few tenths of a second; it is built once per step and solved again in
later iterations with the rest of the fleet's plans and tracks as parameters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.local import SUCCESS_STATUSES, LocalProblem, OCPShape, formulate

GAIN_FLOOR = 1e-9  # the slack s_j <= d_j - Jhat_j stays above this (as in nash.py)
START_GAIN = 1e-6  # a player without gain starts its slack at this x max(1, |d_j|): nearly feasible
MEANINGFUL = 1e-6  # a player's penalty P_j / sigma at d above this x max(1, |d_j|): else it can gain next to
# nothing, and requiring it to gain makes the NLP hang on round-off; it may not lose either
MAX_ITER = 200
OPTIONS = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": MAX_ITER,
           "ipopt.tol": 1e-8, "ipopt.mu_strategy": "adaptive"}


@dataclass(frozen=True)
class BlockSolution:
    """The block's plans at its NBS: (B, H+1, nx) states and (B, H, nu) inputs of its members, in order."""

    success: bool
    status: str
    states: np.ndarray
    inputs: np.ndarray
    solve_time_s: float


class Neighbourhoods:
    """The block NLPs of one planner's shape; `begin` takes a step's games, `solve` one block of it."""

    def __init__(self, model: Model, shape: OCPShape):
        form = formulate(model, shape)
        self.form, self.model = form, model
        self.nx, self.nu, self.H, self.M = model.nx, model.nu, shape.horizon, shape.max_neighbors
        self.nw = form.w.shape[0]
        self.costs = ca.Function("costs", [form.w, form.p], [form.J, form.P])
        self.path = ca.Function("path", [form.w, form.p], [form.g])
        w, altitude = ca.SX.sym("w", self.nw), ca.SX.sym("altitude")
        X = ca.reshape(w[: self.nx * (self.H + 1)], self.nx, self.H + 1)
        self.track = ca.Function("track", [w, altitude],
                                 [ca.vertcat(*[model.sym_position(X[:, h], altitude) for h in range(1, self.H + 1)])])
        sizes = form.params.sizes
        self.slots = sum(sizes[k] for k in ("x0", "u_prev", "altitude", "p_ref"))  # where the neighbour tracks start

    def begin(self, problems: list[LocalProblem], neighbors: list[np.ndarray], d: np.ndarray,
              penalty: np.ndarray) -> None:
        """A step's game: every drone's problem (its parameters: references, masks, planes, box), its neighbour
        slots, the disagreement costs d and penalties P_j / sigma at d, which make the players."""
        self.numeric = [ca.DM(self.form.params.pack(p)) for p in problems]
        self.altitude = np.array([p.altitude for p in problems])
        self.sigma_inv = np.array([p.sigma_inv for p in problems])
        self.neighbors, self.d = neighbors, d
        self.player = penalty > MEANINGFUL * np.maximum(1.0, np.abs(d))
        self._built: dict[tuple, tuple] = {}

    def affected(self, block: np.ndarray) -> np.ndarray:
        """A_c: the members and every drone that has a member among its neighbours."""
        inside = np.zeros(len(self.neighbors), bool)
        inside[block] = True
        return np.array([j for j, nb in enumerate(self.neighbors) if inside[j] or inside[nb].any()], int)

    def solve(self, block: np.ndarray, states: np.ndarray, inputs: np.ndarray, tracks: np.ndarray,
              jhat: np.ndarray) -> BlockSolution:
        """The block's NBS from the profile (N, H+1, nx) states, (N, H, nu) inputs whose (N, H, 3) positions
        at h = 1..H are `tracks` and costs `jhat`."""
        key = tuple(block.tolist())
        if key not in self._built:
            self._built[key] = self._build(block)
        solver, outside, only_tracks, players, bounds = self._built[key]
        w = np.concatenate([states.reshape(len(states), -1), inputs.reshape(len(inputs), -1)], axis=1)
        gain = self.d[players] - jhat[players]
        s0 = np.maximum(gain, START_GAIN * np.maximum(1.0, np.abs(self.d[players])))
        p = np.concatenate([w[outside].ravel(), tracks[only_tracks].ravel(), np.zeros(1)])
        start = time.perf_counter()
        sol = solver(x0=np.concatenate([w[block].ravel(), s0]), p=p, **bounds)
        elapsed = time.perf_counter() - start
        status = str(solver.stats().get("return_status", "unknown"))
        x = np.asarray(sol["x"]).ravel()[: len(block) * self.nw].reshape(len(block), self.nw)
        cut = self.nx * (self.H + 1)
        success = status in SUCCESS_STATUSES and bool(np.all(np.isfinite(x)))
        return BlockSolution(success, status, x[:, :cut].reshape(len(block), self.H + 1, self.nx),
                             x[:, cut:].reshape(len(block), self.H, self.nu), elapsed)

    def _build(self, block: np.ndarray) -> tuple:
        """The block NLP (module docstring): its solver, the drones whose plans (outside A_c's members) and
        tracks (neighbours of A_c only) are parameters, its players and its bounds."""
        members = block.tolist()
        affected = self.affected(block).tolist()
        outside = [j for j in affected if j not in members]
        only_tracks = sorted({m for j in affected for m in self.neighbors[j].tolist()} - set(affected))
        W = [ca.MX.sym(f"w{j}", self.nw) for j in members]
        Wo = ca.MX.sym("w_outside", self.nw * len(outside))
        T = ca.MX.sym("tracks", 3 * self.H * len(only_tracks))
        pad = ca.MX.sym("pad")  # keeps p non-empty
        own = dict(zip(members, W))
        own.update({j: Wo[r * self.nw:(r + 1) * self.nw] for r, j in enumerate(outside)})
        track = {j: self.track(own[j], self.altitude[j]) for j in own}
        track.update({j: T[r * 3 * self.H:(r + 1) * 3 * self.H] for r, j in enumerate(only_tracks)})
        width = 3 * self.H
        jhat = {}
        for j in affected:
            num = self.numeric[j]
            slots = [track[m] for m in self.neighbors[j].tolist()]
            slots += [ca.MX.zeros(width)] * (self.M - len(slots))
            p = ca.vertcat(num[: self.slots], *slots, num[self.slots + width * self.M:])
            J, P = self.costs(own[j], p)
            jhat[j] = J + self.sigma_inv[j] * P
        players = [j for j in affected if self.player[j]]
        others = [j for j in affected if not self.player[j]]
        s = ca.MX.sym("s", len(players))
        g = [self.path(W[r], self.numeric[j]) for r, j in enumerate(members)]
        g.append(s - ca.vertcat(*[self.d[j] - jhat[j] for j in players]))  # s_j <= d_j - Jhat_j
        g += [jhat[j] - self.d[j] for j in others]
        nlp = {"x": ca.vertcat(*W, s), "p": ca.vertcat(Wo, T, pad), "f": -ca.sum1(ca.log(s)), "g": ca.vertcat(*g)}
        solver = ca.nlpsol("neighbourhood_nbs", "ipopt", nlp, OPTIONS)
        b, tol = len(members), 1e-6 * np.maximum(1.0, np.abs(self.d[others]))
        bounds = dict(lbx=np.concatenate([np.tile(self.form.lbw, b), np.full(len(players), GAIN_FLOOR)]),
                      ubx=np.concatenate([np.tile(self.form.ubw, b), np.full(len(players), np.inf)]),
                      lbg=np.concatenate([np.tile(self.form.lbg, b), np.full(len(players) + len(others), -np.inf)]),
                      ubg=np.concatenate([np.tile(self.form.ubg, b), np.zeros(len(players)), tol]))
        return solver, outside, only_tracks, np.array(players, int), bounds
