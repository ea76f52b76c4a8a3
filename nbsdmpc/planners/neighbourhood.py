"""Neighbourhood bargaining (`mode = "schwarz"`): the Nash bargaining problem of one drone's neighbourhood.

Best responses move one drone at a time; in a knot, where nobody can make room before its neighbours do,
each iteration's step is small (measured: `antipodal_circle` N = 20 stays 1-10 short of the NBS's
log-product after 10 iterations, docs/planners.md). Here the drones near drone c bargain jointly:

    max over the plans of the block B_c    sum_{j in A_c, j a player} log(d_j - Jhat_j)
    s.t. every member's local OCP constraints (dynamics, limits, its separating planes and box),
         Jhat_j <= d_j for the drones of A_c that are not players,

with A_c the drones whose costs the block's plans enter (the members and every drone with a member among
its neighbours) and the players the drones whose penalty P_j / sigma at d is more than MEANINGFUL of d_j;
every other plan is a parameter. The log is written with slacks s_j <= d_j - Jhat_j, s_j >= GAIN_FLOOR,
started nearly feasible where d_j - Jhat_j is still 0 (at d). One bargaining iteration solves the block of every
player in turn, each from the profile the last one left: a multiplicative overlapping Schwarz method
(block Gauss-Seidel with overlapping blocks, Lions 1988) on the Nash log-product. Each block is the NBS
of a neighbourhood game in which nobody is worse off than at d, and every member keeps its own planes, so
the profile stays individually rational and safe by the same construction as a single drone's plan.

A member's Jhat is its whole cost; a drone of A_c outside the block keeps the part of its Jhat in the
profile that the members do not enter, plus its slots that hold them at their new tracks
(`local.slot_costs`): the same costs
as writing out its whole cost, on a graph that grows with the members' neighbourhoods only (at N = 100 on
the bench's star -> spiral a fourth less compute than the whole costs, in the same Ipopt iterations).
Every number of a block NLP is a parameter (the problems' parameters and d of A_c, the tracks of A_c in
the profile, the other drones' fixed part of Jhat, the tracks of the members' other neighbours), so one solver
serves every block of the same structure (sizes, who is whose neighbour, who is a player) in every step of
a run; a build (0.5-1 s, most of it CasADi's Jacobian of the constraints: the dense Jhat rows spoil the
colouring of the members' banded rows) is paid once while the solver is among the SOLVERS_KEPT last used.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nbsdmpc.models import Model
from nbsdmpc.ocp.local import SUCCESS_STATUSES, LocalProblem, OCPShape, formulate, slot_costs

GAIN_FLOOR = 1e-9  # the slack s_j <= d_j - Jhat_j stays above this (as in nash.py)
START_GAIN = 1e-6  # a player without gain starts its slack at this x max(1, |d_j|): nearly feasible
MEANINGFUL = 1e-6  # a player's penalty P_j / sigma at d above this x max(1, |d_j|): else it can gain next to
# nothing, and requiring it to gain makes the NLP hang on round-off; it may not lose either
# Ipopt from a warm start: a small monotone barrier keeps it near the start (measured on the knot of
# antipodal_circle N = 20, step 104, 80 block solves: 50 iterations a solve with the adaptive barrier and
# tol 1e-8, 24 with these; the step 116 s -> 43 s, the gap to the NBS 2e-6 -> 5e-5); expanded to SX
# block solvers kept (least recently used dropped): a run meets thousands of structures (crossing_flows
# N = 20, 200 steps, all kept: killed for memory at 17 GB), a step reuses a few dozen
SOLVERS_KEPT = 64
OPTIONS = {"print_time": False, "expand": True, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": 200,
           "ipopt.tol": 1e-6, "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-5}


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
        self.slot = slot_costs(shape)
        self.path = ca.Function("path", [form.w, form.p], [form.g])
        w, altitude = ca.SX.sym("w", self.nw), ca.SX.sym("altitude")
        X = ca.reshape(w[: self.nx * (self.H + 1)], self.nx, self.H + 1)
        self.track = ca.Function("track", [w, altitude],
                                 [ca.vertcat(*[model.sym_position(X[:, h], altitude) for h in range(1, self.H + 1)])])
        sizes = form.params.sizes
        self.offset = dict(zip(sizes, np.cumsum([0, *sizes.values()])))  # where each part of p starts
        self.slots = self.offset["nbr"]  # the neighbour tracks
        self._solvers: OrderedDict[tuple, ca.Function] = OrderedDict()  # per block structure, least recently used last

    def __getstate__(self) -> dict:
        """A checkpoint leaves the block solvers out: a cache (each solve starts from its own x0), rebuilt on
        first use after the resume, the same flight (tests/test_checkpoint.py); tens of MB each otherwise."""
        return {**self.__dict__, "_solvers": OrderedDict()}

    def begin(self, problems: list[LocalProblem], neighbors: list[np.ndarray], d: np.ndarray,
              penalty: np.ndarray) -> None:
        """A step's game: every drone's problem (its parameters: references, masks, planes, box), its neighbour
        slots, the disagreement costs d and penalties P_j / sigma at d, which make the players."""
        self.numeric = np.array([self.form.params.pack(p) for p in problems])
        self.neighbors, self.d = neighbors, d
        self.player = penalty > MEANINGFUL * np.maximum(1.0, np.abs(d))

    def affected(self, block: np.ndarray) -> np.ndarray:
        """A_c: the members and every drone that has a member among its neighbours."""
        inside = np.zeros(len(self.neighbors), bool)
        inside[block] = True
        return np.array([j for j, nb in enumerate(self.neighbors) if inside[j] or inside[nb].any()], int)

    def solve(self, block: np.ndarray, states: np.ndarray, inputs: np.ndarray, tracks: np.ndarray,
              jhat: np.ndarray) -> BlockSolution:
        """The block's NBS from the profile (N, H+1, nx) states, (N, H, nu) inputs whose (N, H, 3) positions
        at h = 1..H are `tracks` and costs `jhat`."""
        key, (order, only_tracks) = self._structure(block)
        solver, b = self._solver(key), len(block)
        players = order[np.array(key[-1], bool)]
        w = np.concatenate([states.reshape(len(states), -1), inputs.reshape(len(inputs), -1)], axis=1)
        s0 = np.maximum(self.d[players] - jhat[players], START_GAIN * np.maximum(1.0, np.abs(self.d[players])))
        p = self.parameters(key, order, only_tracks, w, tracks)
        start = time.perf_counter()
        sol = solver(x0=np.concatenate([w[block].ravel(), s0]), p=p,
                     lbx=np.concatenate([np.tile(self.form.lbw, b), np.full(len(players), GAIN_FLOOR)]),
                     ubx=np.concatenate([np.tile(self.form.ubw, b), np.full(len(players), np.inf)]),
                     lbg=np.concatenate([np.tile(self.form.lbg, b), np.full(len(order), -np.inf)]),
                     ubg=np.concatenate([np.tile(self.form.ubg, b), np.zeros(len(order))]))
        elapsed = time.perf_counter() - start
        status = str(solver.stats().get("return_status", "unknown"))
        x = np.asarray(sol["x"]).ravel()[: b * self.nw].reshape(b, self.nw)
        cut = self.nx * (self.H + 1)
        success = status in SUCCESS_STATUSES and bool(np.all(np.isfinite(x)))
        return BlockSolution(success, status, x[:, :cut].reshape(b, self.H + 1, self.nx),
                             x[:, cut:].reshape(b, self.H, self.nu), elapsed)

    def _solver(self, key: tuple) -> ca.Function:
        """The block solver of a structure: built on first use, kept while among the SOLVERS_KEPT last used."""
        if key in self._solvers:
            self._solvers.move_to_end(key)
        else:
            self._solvers[key] = self._build(key)
            if len(self._solvers) > SOLVERS_KEPT:
                self._solvers.popitem(last=False)
        return self._solvers[key]

    def parameters(self, key: tuple, order: np.ndarray, only_tracks: list[int], w: np.ndarray,
                   tracks: np.ndarray) -> np.ndarray:
        """The block NLP's p (`_build`) for the structure `key` with A_c in `order` (the members first) in the
        profile: plans `w` (N, nw), tracks (N, H, 3)."""
        outside = order[key[0]:]
        return np.concatenate([self.numeric[order].ravel(), self.d[order], tracks[outside].ravel(),
                               self._fixed_costs(key, order, w, tracks), tracks[only_tracks].ravel()])

    def _fixed_costs(self, key: tuple, order: np.ndarray, w: np.ndarray, tracks: np.ndarray) -> np.ndarray:
        """Per drone of A_c outside the block: its Jhat in the profile less what its slots that hold members
        add there, the part of its costs the block's plans do not move."""
        b, outside_slots = key[0], key[4]
        out = self._profile_costs(order[b:], w, tracks)
        for q, slots in enumerate(outside_slots):
            j = order[b + q]
            for i, r in slots:
                J, P = self.slot(tracks[j].ravel(), tracks[order[r]].ravel(), *self._slot_numbers(self.numeric[j], i))
                out[q] -= float(J) + self.numeric[j][self.offset["sigma_inv"]] * float(P)
        return out

    def _slot_numbers(self, p, i: int) -> tuple:
        """Slot i's scale, masks and formation offset in a drone's problem parameters p (numbers or symbols)."""
        width, at = 3 * self.H, self.offset
        return (p[at["nbr_scale"] + i], p[at["nbr_mask"] + i], p[at["conn_mask"] + i],
                p[at["nbr_off"] + width * i: at["nbr_off"] + width * (i + 1)])

    def _profile_costs(self, drones: np.ndarray, w: np.ndarray, tracks: np.ndarray) -> np.ndarray:
        """Jhat of `drones` in the profile (plans `w`, everyone's tracks `tracks`)."""
        out = np.zeros(len(drones))
        for r, q in enumerate(drones):
            nbr = np.zeros((self.M, 3 * self.H))
            nbr[: len(self.neighbors[q])] = tracks[self.neighbors[q]].reshape(len(self.neighbors[q]), -1)
            p = self.numeric[q].copy()
            p[self.slots: self.slots + nbr.size] = nbr.ravel()
            J, P = self.costs(w[q], p)
            out[r] = float(J) + p[self.offset["sigma_inv"]] * float(P)
        return out

    def _structure(self, block: np.ndarray) -> tuple[tuple, tuple[np.ndarray, list[int]]]:
        """What the block NLP depends on beyond numbers, as a key of solvers shared by all blocks and steps
        alike: the members, the other drones of A_c, the drones whose tracks only the members' costs take,
        whom each slot of each member refers to, which slots of the other drones of A_c hold a member, who
        is a player. Also A_c in the NLP's order and the track-only drones."""
        members = block.tolist()
        outside = [j for j in self.affected(block).tolist() if j not in members]
        order = members + outside
        only_tracks = sorted({m for j in members for m in self.neighbors[j].tolist()} - set(order))
        local = {j: r for r, j in enumerate(order + only_tracks)}
        member_slots = tuple(tuple(local[m] for m in self.neighbors[j].tolist()) for j in members)
        rank = {j: r for r, j in enumerate(members)}
        outside_slots = tuple(tuple((i, rank[m]) for i, m in enumerate(self.neighbors[j].tolist()) if m in rank)
                              for j in outside)
        players = tuple(bool(self.player[j]) for j in order)
        key = (len(members), len(outside), len(only_tracks), member_slots, outside_slots, players)
        return key, (np.array(order), only_tracks)

    def _build(self, key: tuple) -> ca.Function:
        """The block NLP (module docstring) of a structure: decision the members' plans and the players'
        slacks; parameters the problems' numbers and d of A_c, the tracks of the other drones of A_c in the
        profile, their fixed costs (`_fixed_costs`) and the track-only drones' tracks. A member's Jhat is its
        whole cost; another drone's is its fixed cost plus its slots that hold a member (slot_costs): the
        same costs as the full NLP, on a graph that grows with the members' neighbourhoods only."""
        b, n_out, n_tracks, member_slots, outside_slots, player = key
        n, size, width = b + n_out, self.form.params.vector.shape[0], 3 * self.H
        W = ca.SX.sym("w", self.nw, b)
        numbers, d = ca.SX.sym("p", size, n), ca.SX.sym("d", n)
        To, fixed = ca.SX.sym("tracks_outside", width, n_out), ca.SX.sym("fixed_costs", n_out)
        T = ca.SX.sym("tracks", width, n_tracks)
        track = [self.track(W[:, r], numbers[self.offset["altitude"], r]) for r in range(b)]
        track += [To[:, q] for q in range(n_out)] + [T[:, r] for r in range(n_tracks)]
        sigma_inv = numbers[self.offset["sigma_inv"], :]
        jhat = []
        for r in range(b):
            nbr = [track[t] for t in member_slots[r]] + [ca.SX.zeros(width)] * (self.M - len(member_slots[r]))
            p = numbers[:, r]
            J, P = self.costs(W[:, r], ca.vertcat(p[: self.slots], *nbr, p[self.slots + width * self.M:]))
            jhat.append(J + sigma_inv[r] * P)
        for q in range(n_out):
            moved = fixed[q]
            for i, r in outside_slots[q]:
                J, P = self.slot(To[:, q], track[r], *self._slot_numbers(numbers[:, b + q], i))
                moved += J + sigma_inv[b + q] * P
            jhat.append(moved)
        players = [q for q in range(n) if player[q]]
        s = ca.SX.sym("s", len(players))
        g = [self.path(W[:, r], numbers[:, r]) for r in range(b)]
        g.append(s - ca.vertcat(*[d[q] - jhat[q] for q in players]))  # s_j <= d_j - Jhat_j
        g += [jhat[q] - d[q] for q in range(n) if not player[q]]
        nlp = {"x": ca.vertcat(ca.vec(W), s),
               "p": ca.vertcat(ca.vec(numbers), d, ca.vec(To), fixed, ca.vec(T)),
               "f": -ca.sum1(ca.log(s)), "g": ca.vertcat(*g)}
        return ca.nlpsol("neighbourhood_nbs", "ipopt", nlp, OPTIONS)
