"""The fleet of local MPCs shared by decentralized MPC and NBS-DMPC.

It owns each drone's plan (`Plans`, with the documented fallback when a solve fails), picks each
drone's neighbours (communication range d_com, KD-tree, then the `max_neighbors` whose predicted paths
come closest get a penalty term, the `plane_neighbors` closest a separating plane), builds the hard
collision rows to them and to the obstacles (separation.py) and the local problems, runs them on an
executor, and guards what flies (`safe`).

The deadlock rule (`plans.Detours`) replaces a stuck drone's reference by a detour point.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.ocp.gn_sqp import compiler
from nbsdmpc.ocp.local import LocalProblem, LocalSolution, OCPShape
from nbsdmpc.ocp.parallel import SolverSpec, check_executor, make_executor
from nbsdmpc.ocp.separation import (TOLERANCE_M, Planes, chord_deviation, clearance, near_pairs, obstacle_planes,
                                    planes, scaling)
from nbsdmpc.planners.plans import Detours, Plans
from nbsdmpc.problem.faults import Links, braking
from nbsdmpc.problem.reference import REFERENCE_SPEED_FRACTION, Reference
from nbsdmpc.problem.scenario import Scenario
from nbsdmpc.problem.settings import read_table

LOCAL_SOLVERS = ("ipopt", "gn-sqp")
CODEGEN_RULES = ("auto", "on", "off")  # auto: on when a C compiler exists and the run is long (AUTO_CODEGEN_DRONE_STEPS)
AUTO_CODEGEN_DRONE_STEPS = 20_000  # drones x steps from which a compile (~5 s once per shape) pays for itself
COLLISION_RULES = ("hard", "penalty")  # hard planes + comfort penalty (default), or the seed's penalty only


@dataclass(frozen=True)
class LocalSettings:
    """Settings of the local MPC, read from the scenario's [planner.NAME] table."""

    sigma: float = 0.01  # sigma: the penalty weight is 1/sigma (seed 003)
    d_com: float = 60.0  # m, communication range: only drones this close are neighbours
    max_neighbors: int = 8  # neighbours with a collision term in each local NLP
    plane_neighbors: int = 24  # hard: neighbours with separating-plane rows (the closest; >= max_neighbors)
    margin: float = 0.2  # the penalty acts below d_safe (1 + margin)
    keep_connected: bool = False  # penalize leaving d_com of the neighbours (seed 003 formation integrity)
    right_hand_bias: float = 0.1  # neighbours are seen shifted left by this fraction of d_safe (tie-break)
    max_iter: int = 200  # iterations per local solve (Ipopt or GN-SQP)
    tol: float = 1e-6  # Ipopt tolerance
    solver: str = "gn-sqp"  # local solver: "gn-sqp" (Gauss-Newton SQP with DAQP, nbsdmpc/ocp/gn_sqp.py) or "ipopt"
    codegen: str = "auto"  # gn-sqp: compile its functions with the C compiler: on | off | auto (CODEGEN_RULES)
    workers: int = 0  # worker processes (Ray actors); 0 = one per core, 1 = serial in this process
    executor: str = "local"  # local | ray (nbsdmpc.ocp.parallel)
    address: str = ""  # Ray cluster address HOST:PORT; "" = a local Ray
    wind_estimate: bool = False  # predict with an estimate of the drift the wind causes (seed 003)
    wind_gain: float = 0.3  # per step, the estimate moves this fraction of the way to the latest residual
    collision: str = "hard"  # "hard": separating planes, plans end at rest (separation.py); "penalty": seed 003

    @classmethod
    def from_table(cls, table: dict, where: str, extra: dict | None = None) -> tuple["LocalSettings", dict]:
        """Validate a [planner.NAME] table; `extra` holds planner-specific keys and their defaults."""
        extra = dict(extra or {})
        if isinstance(table.get("codegen"), bool):  # codegen = true / false, as before "auto" existed
            table = {**table, "codegen": "on" if table["codegen"] else "off"}
        own_defaults = {f: getattr(cls, f) for f in cls.__dataclass_fields__}
        values = read_table(table, {**own_defaults, **extra}, where)
        settings = cls(**{k: v for k, v in values.items() if k in own_defaults})
        settings.check(where)
        return settings, {k: v for k, v in values.items() if k in extra}

    def check(self, where: str) -> None:
        if self.solver not in LOCAL_SOLVERS:
            raise InputError(f'{where}.solver: unknown value "{self.solver}"; expected one of {", ".join(LOCAL_SOLVERS)}')
        if self.collision not in COLLISION_RULES:
            raise InputError(f'{where}.collision: unknown value "{self.collision}"; expected one of '
                             f'{", ".join(COLLISION_RULES)}')
        if self.codegen not in CODEGEN_RULES:
            raise InputError(f'{where}.codegen: unknown value "{self.codegen}"; expected one of '
                             f'{", ".join(CODEGEN_RULES)} (or true / false)')
        if self.codegen == "on" and self.solver != "gn-sqp":
            raise InputError(f'{where}.codegen: applies to solver = "gn-sqp" only, got solver = "{self.solver}"')
        if self.codegen == "on" and compiler() is None:
            raise InputError(f"{where}.codegen: needs a C compiler (CC, default gcc), none found on the PATH")
        positive = {"sigma": self.sigma, "d_com": self.d_com, "tol": self.tol}
        for key, value in positive.items():
            if not value > 0:
                raise InputError(f"{where}.{key}: expected a number > 0, got {value:g}")
        if not 0 < self.wind_gain <= 1:
            raise InputError(f"{where}.wind_gain: expected a number > 0 and <= 1, got {self.wind_gain:g}")
        for key in ("margin", "right_hand_bias"):
            if getattr(self, key) < 0:
                raise InputError(f"{where}.{key}: expected a number >= 0, got {getattr(self, key):g}")
        if self.max_neighbors < 0 or self.max_iter < 1 or self.workers < 0:
            raise InputError(f"{where}: expected max_neighbors >= 0, max_iter >= 1, workers >= 0")
        if self.collision == "hard" and self.plane_neighbors < self.max_neighbors:
            raise InputError(f"{where}.plane_neighbors: expected a number >= max_neighbors ({self.max_neighbors}), "
                             f"got {self.plane_neighbors}")
        check_executor(self.executor, self.address, where)


def compiles(settings: LocalSettings, scenario: Scenario) -> bool:
    """Whether the local solver runs as compiled C: codegen = "on", or "auto" for a GN-SQP run of at least
    AUTO_CODEGEN_DRONE_STEPS drone-steps on a machine with a C compiler (short runs and tests stay in
    CasADi's virtual machine, which needs no compile)."""
    if settings.solver != "gn-sqp" or settings.codegen == "off":
        return False
    steps = scenario.n_agents * round(scenario.duration / scenario.dt)
    return settings.codegen == "on" or (steps >= AUTO_CODEGEN_DRONE_STEPS and compiler() is not None)


def obstacle_tracks(scenario: Scenario, k: int, horizon: int) -> np.ndarray:
    """(O, H, 3) the obstacles' centres at times k+1..k+H (scripted paths and velocities), for every planner."""
    times = (k + np.arange(1, horizon + 1)) * scenario.dt
    return np.array([o.at(times) for o in scenario.obstacles]).reshape(len(scenario.obstacles), horizon, 3)


def within_reach(refs: np.ndarray, here: np.ndarray, reach: float) -> np.ndarray:
    """(H, N, 3) horizon references pulled into the ball of radius `reach` (what a drone can fly in one
    horizon) about each drone's position `here` (N, 3): a blocked drone's reference runs on with the show's
    clock, and without the cap its tracking pull would grow with the lag (metrics keep the true reference)."""
    gap = refs - here[None]
    norm = np.linalg.norm(gap, axis=2, keepdims=True)
    return here[None] + gap * np.minimum(1.0, reach / np.maximum(norm, 1e-12))


def pair_slots(counts) -> tuple[np.ndarray, np.ndarray]:
    """For lists of counts[i] neighbours of drone i, flattened: each pair's drone and its slot in the list."""
    counts = np.asarray(counts, int)
    owners = np.repeat(np.arange(len(counts)), counts)
    return owners, np.arange(len(owners)) - np.repeat(np.cumsum(counts) - counts, counts)


@dataclass(frozen=True)
class StepPlanes:
    """One step's planes of every drone i to its neighbours, pairs offsets[i]:offsets[i + 1]."""

    offsets: np.ndarray  # (N + 1,)
    others: np.ndarray  # (P,) the neighbour of each pair
    planes: Planes  # (P, ...) seen from the drone
    required: np.ndarray  # (P,) the half-gap b the drone keeps

    def rows(self, agents: np.ndarray, slots: int, buffer: float) -> tuple[np.ndarray, np.ndarray]:
        """(len(agents), slots, H, 3) normals and (len(agents), slots, H, 2) lower bounds (asking `buffer` more
        than b) of the plane rows of `agents`; unused slots hold rows that never bind."""
        H = self.planes.half_gap.shape[1]
        counts = np.diff(self.offsets)[agents]
        row, slot = pair_slots(counts)
        pairs = np.repeat(self.offsets[agents], counts) + slot  # the pairs of `agents`, in order
        normal, lower = np.zeros((len(agents), slots, H, 3)), np.full((len(agents), slots, H, 2), -1.0)
        picked = self.planes.take(pairs)
        normal[row, slot] = picked.normal
        lower[row, slot] = picked.lower(self.required[pairs] + buffer)
        return normal, lower

    def of(self, i: int) -> tuple[np.ndarray, Planes, np.ndarray]:
        """Drone i's neighbour ids, planes and half-gaps."""
        pairs = slice(self.offsets[i], self.offsets[i + 1])
        return self.others[pairs], self.planes.take(pairs), self.required[pairs]


class Fleet:
    """Plans, neighbours, problems and fallbacks of all drones of one run."""

    def __init__(self, scenario: Scenario, reference: Reference, settings: LocalSettings):
        self.scenario, self.reference, self.settings = scenario, reference, settings
        self.model = scenario.make_model()
        self.H = scenario.horizon
        self.n = scenario.n_agents
        self.M = min(settings.max_neighbors, self.n - 1)
        self.hard = settings.collision == "hard"
        self.Mp = min(settings.plane_neighbors, self.n - 1) if self.hard else 0  # neighbours with plane rows
        self.O = len(scenario.obstacles)
        if self.hard and self.model.hover_error():
            raise InputError(f'{scenario.source}: limits: collision = "hard" needs plans that can end at rest, but '
                             f'{self.model.hover_error()}; expected v_min = 0 or collision = "penalty"')
        self.shape = shape = OCPShape(
            horizon=self.H, max_neighbors=self.M, max_obstacles=self.O, q=scenario.q, r=scenario.r,
            d_safe=scenario.d_safe, downwash=scenario.downwash, margin=settings.margin, d_com=settings.d_com,
            workspace_min=tuple(scenario.workspace_min), workspace_max=tuple(scenario.workspace_max),
            max_iter=settings.max_iter, tol=settings.tol, solver=settings.solver,
            codegen=compiles(settings, scenario), q_formation=scenario.q_formation, beta=scenario.beta,
            v_ref=REFERENCE_SPEED_FRACTION * self.model.v_max, hard=self.hard,
            plane_slots=self.Mp + self.O if self.hard else 0, keep_connected=settings.keep_connected,
        )
        spec = SolverSpec(self.model.name, scenario.dt, dict(self.model.limits), shape)
        self.executor = make_executor(spec, settings.workers, self.n, settings.executor, settings.address)
        self.altitude = scenario.starts[:, 2].copy()
        self.plans = Plans(self.model, self.H, self.altitude, at_rest=self.hard)
        self.scale = scaling(scenario.downwash)
        self.delta = chord_deviation(self.model.accel_bound, scenario.dt, scenario.downwash)
        self.required = scenario.d_safe / 2 + self.delta  # b: the half-gap each drone keeps (separation.py)
        self.delta_m = chord_deviation(self.model.accel_bound, scenario.dt, 1.0)  # the same, unscaled (obstacles)
        self.obstacle_rows = (np.zeros((self.n, 0, self.H, 3)), np.zeros((self.n, 0, self.H, 2)))
        self.buffer = 1e-3 * scenario.d_safe  # the solver's rows ask this much more: room for its round-off
        self.reach = self.model.v_max * max(self.scale) * scenario.dt  # scaled distance flown per step, at most
        self.step_planes: StepPlanes | None = None  # this step's planes of every drone to its neighbours
        self.slack = (0, 0.0)  # this step: drones whose committed plans miss d_safe, the largest miss (m)
        self.detours = Detours(self.n, self.H, scenario.d_safe, scenario.dt, reference)
        faults = scenario.faults
        self.links = Links(faults, self.n, self.H, scenario.seed) if faults.comm_loss > 0 else None
        self.stale_scale = 1.0 + faults.stale_margin / (1.0 + settings.margin)
        self.drift = np.zeros((self.n, 3))  # the wind estimate, m/s
        self.dropped = np.zeros(self.n, bool)
        self._box: tuple[np.ndarray, np.ndarray] | None = None
        self._references: tuple[int, np.ndarray | None] = (-1, None)  # (step, horizon_references of that step)

    def begin_step(self, k: int, states: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Shifted predictions and neighbours for step k (as each drone's radio delivered them);
        updates the wind estimate and the dropped drones; starts detours for stuck drones."""
        self.dropped = self.scenario.faults.dropped(k * self.scenario.dt, self.n)
        self._box = None  # this step's workspace boxes (they follow the committed plans)
        if self.settings.wind_estimate:
            self._estimate_drift(states)
        predictions = self.plans.shifted(states, self.drift if self.settings.wind_estimate else None)
        self.detours.update(k, predictions[:, 0], self.plans.positions)
        ranked = self.ranked(predictions[:, 0], predictions, max(self.M, self.Mp))
        neighbors = [np.sort(ids[: self.M]) for ids in ranked]
        if self.links is not None:
            self.links.exchange(predictions, neighbors)
        if self.hard:
            miss = self._plan_planes(predictions, [np.sort(ids[: self.Mp]) for ids in ranked])
            normal, lower, obstacle_miss = self._obstacle_planes(k)
            self.obstacle_rows = normal, lower
            short = np.maximum(miss, obstacle_miss)
            self.slack = (int(np.sum(short > TOLERANCE_M)), float(short.max(initial=0.0)))
        return predictions, neighbors

    # ---- hard collision constraints (separation.py)
    def _pair_planes(self, owners: np.ndarray, others: np.ndarray, fresh: np.ndarray) -> tuple[Planes, np.ndarray]:
        """The planes of drones `owners` to drones `others` (pairwise) from the committed plans `fresh` as each
        owner's radio delivered them, and the half-gap b each owner must keep: d_safe / 2 + delta, widened for
        a plan of age a by the distance that neighbour can have flown since (v_max a dt)."""
        own = self.plans.committed[1][owners]
        if self.links is None:
            return planes(own, fresh[others], self.scale, ahead=others > owners), np.full(len(others), self.required)
        seen = self.links.seen_pairs(owners, others, fresh)
        required = self.required + self.reach * self.links.age[owners, others]
        return planes(own, seen, self.scale, ahead=others > owners), required

    def _plan_planes(self, predictions: np.ndarray, neighbors: list[np.ndarray]) -> np.ndarray:
        """This step's planes of every drone to its neighbours (one batch); (N,) by how much each drone's
        committed plan misses d_safe to them (m, 0 if not)."""
        self.tree = cKDTree(predictions[:, 0] * self.scale)
        counts = [len(ids) for ids in neighbors]
        owners, _ = pair_slots(counts)
        others = np.concatenate([*neighbors, np.zeros(0, int)])
        plane, required = self._pair_planes(owners, others, predictions)
        self.step_planes = StepPlanes(np.concatenate([[0], np.cumsum(counts)]).astype(int), others, plane, required)
        miss = np.zeros(self.n)  # against d_safe / 2 + delta itself, not the widening for stale plans
        if len(owners):
            np.maximum.at(miss, owners, np.max(self.required - plane.half_gap, axis=1))
        return 2 * miss

    def _obstacle_planes(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This step's plane rows of every drone to every obstacle, in the drone's scaled coordinates:
        (N, O, H, 3) normals, (N, O, H, 2) lower bounds (R + delta, asking `buffer` more), from the committed
        plans and the obstacles' scripted centres at k..k+H; and (N,) by how much each drone's committed plan
        misses R + delta to an obstacle (m; a moving obstacle can reach a drone at rest: counted as slack)."""
        N, O, H = self.n, self.O, self.H
        if O == 0:
            return np.zeros((N, 0, H, 3)), np.zeros((N, 0, H, 2)), np.zeros(N)
        times = (k + np.arange(H + 1)) * self.scenario.dt
        tracks = np.array([o.at(times) for o in self.scenario.obstacles])  # (O, H+1, 3)
        metric = np.array([[1.0, 1.0, 0.0] if o.shape == "cylinder" else [1.0, 1.0, 1.0]
                           for o in self.scenario.obstacles])[:, None]  # (O, 1, 3)
        keep = np.array([o.radius for o in self.scenario.obstacles]) + self.delta_m  # R + delta
        own = np.repeat(self.plans.committed[1], O, axis=0)  # pairs (i, o), o fastest
        plane = obstacle_planes(own, np.tile(tracks, (N, 1, 1)), np.tile(metric, (N, 1, 1)))
        lower = plane.lower(np.tile(keep, N) + self.buffer)
        normal = plane.normal * np.tile(metric, (N, 1, 1)) / self.scale  # n . metric p = (n metric / scale) . q
        miss = np.maximum(np.tile(keep, N)[:, None] - plane.half_gap, 0.0).max(axis=1).reshape(N, O).max(axis=1)
        return normal.reshape(N, O, H, 3), lower.reshape(N, O, H, 2), miss

    def safe(self, agents: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """(len(agents),) bool: whether plan positions[r] (H+1, 3) of drone agents[r] keeps its side of the
        plane to every drone it could reach, not only the M in its problem: a drone farther than
        2 (b + D) + 2 v_max (H + 1) dt now, with D the plan's largest departure from the committed plan,
        cannot be on the wrong side of its plane."""
        agents = np.asarray(agents, int)
        committed = self.plans.committed[1]
        departure = np.max(np.linalg.norm((positions - committed[agents]) * self.scale, axis=2), axis=1)
        widest = self.required + (0 if self.links is None else self.reach * self.links.age[agents].max(axis=1))
        radius = 2 * (widest + departure) + 2 * self.reach * (self.H + 1)
        rows, others = near_pairs(self.tree, committed[agents, 0] * self.scale, radius, agents)
        worst = np.full(len(agents), np.inf)
        if len(rows):
            plane, required = self._pair_planes(agents[rows], others, committed)
            room = clearance(plane.normal, positions[rows], plane.lower(required), self.scale)
            np.minimum.at(worst, rows, room)
        if self.O:  # the obstacle rows as the problems hold them, less the buffer
            normal, lower = (a[agents].reshape(len(agents) * self.O, self.H, -1) for a in self.obstacle_rows)
            room = clearance(normal, np.repeat(positions, self.O, axis=0), lower - self.buffer, self.scale)
            worst = np.minimum(worst, room.reshape(len(agents), self.O).min(axis=1))
        return worst >= -TOLERANCE_M

    def _estimate_drift(self, states: np.ndarray) -> None:
        """Move the drift estimate toward (measured - predicted position) / dt of the last fresh plans."""
        if self.plans.positions is None:
            return
        here = self.model.positions(states, self.altitude)
        residual = (here - self.plans.positions[:, 1]) / self.scenario.dt
        fresh = (self.plans.used == 0)[:, None]
        self.drift = np.where(fresh, self.drift + self.settings.wind_gain * residual, self.drift)
        norm = np.linalg.norm(self.drift, axis=1, keepdims=True)
        self.drift *= np.minimum(1.0, self.model.v_max / np.maximum(norm, 1e-12))

    def set_reference(self, reference: Reference) -> None:
        """Follow `reference` from now on (a re-assignment after a dropout, faults.py)."""
        self.reference = self.detours.reference = reference
        self._references = (-1, None)

    def horizon_references(self, k: int) -> np.ndarray:
        """(H, N, 3) every drone's true reference at times k+1..k+H (computed once per step)."""
        if self._references[0] != k:
            self._references = (k, self.reference.positions((k + np.arange(1, self.H + 1)) * self.scenario.dt))
        return self._references[1]

    def info_age(self) -> tuple[float, int, float] | None:
        """This step's age of information (mean, max over the neighbour links) and % of messages lost."""
        return self.links.log[-1] if self.links is not None and self.links.log else None

    def detouring(self, k: int) -> int:
        """How many drones fly a detour (deadlock rule) in step k."""
        return self.detours.count(k)

    def close(self) -> None:
        self.executor.close()

    # ---- predictions and neighbours
    def ranked(self, positions: np.ndarray, predictions: np.ndarray, count: int) -> list[np.ndarray]:
        """For each drone the (up to `count`) drones within d_com whose predicted paths come closest, closest
        first: the first M are its neighbours, the first Mp those it has separating planes to."""
        if count == 0:
            return [np.zeros(0, int) for _ in range(self.n)]
        pairs = cKDTree(positions).query_pairs(self.settings.d_com, output_type="ndarray")  # i < j
        gap = np.linalg.norm((predictions[pairs[:, 1]] - predictions[pairs[:, 0]]) * self.scale, axis=2).min(axis=1)
        owner, other = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
        gap = np.concatenate([gap, gap])
        order = np.lexsort((other, gap, owner))  # by drone, then gap, ties to the lower index
        starts = np.searchsorted(owner[order], np.arange(self.n + 1))
        return [other[order[a:b]][:count] for a, b in zip(starts[:-1], starts[1:])]

    def _biased(self, own: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Right-hand rule: shift each neighbour's predicted position `others` (..., H, 3) to the left of the
        drone at `own` (same shape), horizontally.

        Two drones flying head-on are a symmetric saddle of the penalized cost where both stop; with
        every drone seeing the others slightly to its left, all pass on the right (the shift is covered
        by the planning margin)."""
        bias = self.settings.right_hand_bias * self.scenario.d_safe
        if bias == 0 or len(others) == 0:
            return others
        rel = others[..., :2] - own[..., :2]
        norm = np.linalg.norm(rel, axis=-1, keepdims=True)
        left = np.stack([-rel[..., 1], rel[..., 0]], axis=-1) / np.maximum(norm, 1e-9)
        out = others.copy()
        out[..., :2] += bias * left
        return out

    def obstacle_tracks(self, k: int) -> np.ndarray:
        """(O, H, 3) obstacle centres at times k+1..k+H."""
        return obstacle_tracks(self.scenario, k, self.H)

    # ---- problems and solutions
    def problems(self, k: int, states: np.ndarray, u_prev: np.ndarray, predictions: np.ndarray,
                 neighbors: list[np.ndarray], sigma_inv: np.ndarray, new_step: bool,
                 agents: np.ndarray | None = None, pair_weight: np.ndarray | None = None,
                 biased: bool = True) -> list[LocalProblem]:
        """The local problems of `agents` (default all) against the given neighbour predictions; `pair_weight`
        (N, M) scales each neighbour's collision penalty (default 1; the Nash bargaining's weights);
        `biased` = False leaves the neighbours where they are predicted (no right-hand shift)."""
        agents = np.arange(self.n) if agents is None else np.asarray(agents, int)
        times = (k + np.arange(1, self.H + 1)) * self.scenario.dt
        true_refs = self.horizon_references(k)
        refs = self.detours.apply(k, true_refs)[:, agents]
        if self.hard:  # the seed's penalty-only planner (the ablation) keeps its uncapped reference
            refs = within_reach(refs, self.model.positions(states[agents], self.altitude[agents]),
                                self.model.v_max * self.H * self.scenario.dt)
        obstacles = self.obstacle_tracks(k)
        radius = np.array([o.radius for o in self.scenario.obstacles])
        cylinder = np.array([o.shape == "cylinder" for o in self.scenario.obstacles], float)
        waypoints = self.reference.waypoints(times) if self.scenario.beta > 0 else None
        table = self._neighbor_table(predictions, neighbors, agents, true_refs, biased)
        mask = table["mask"] if pair_weight is None else table["mask"] * pair_weight[agents]
        box = self.boxes() if self.hard else None
        out = []
        for r, i in enumerate(agents):
            out.append(LocalProblem(
                agent=int(i), x0=states[i], u_prev=u_prev[i], altitude=float(self.altitude[i]),
                p_ref=refs[:, r], neighbors=table["nbr"][r], neighbor_mask=mask[r],
                connect_mask=table["mask"][r] if self.settings.keep_connected else np.zeros(self.M),
                obstacles=obstacles, obstacle_radius=radius, obstacle_cylinder=cylinder,
                obstacle_mask=np.ones(self.O), sigma_inv=float(sigma_inv[i]), neighbor_offset=table["offset"][r],
                waypoint=None if waypoints is None else waypoints[:, i], new_step=new_step,
                neighbor_scale=table["scale"][r], drift=self.drift[i] if self.settings.wind_estimate else None,
                plane_normal=table["normal"][r], plane_lower=table["lower"][r],
                committed=(self.plans.committed[2][i], self.plans.committed[0][i]) if self.hard else None,
                box=(box[0][i], box[1][i]) if self.hard else None,
            ))
        return out

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) lower and upper corners every planned sample keeps to: the workspace tightened by the largest
        deviation of the motion from the chord between two samples (so the box holds between samples too)
        and the solver's buffer, widened per drone and axis to its committed plan where that plan is outside
        (after wind or a drone starting at the edge), so the committed plan stays a feasible point."""
        if self._box is None:  # once per step
            inset = self.delta_m + self.buffer
            committed = self.plans.committed[1][:, 1:]  # (N, H, 3)
            lower = np.minimum(np.asarray(self.scenario.workspace_min, float) + inset, committed.min(axis=1))
            upper = np.maximum(np.asarray(self.scenario.workspace_max, float) - inset, committed.max(axis=1))
            self._box = lower, upper
        return self._box

    def _neighbor_table(self, predictions: np.ndarray, neighbors: list[np.ndarray], agents: np.ndarray,
                        true_refs: np.ndarray, biased: bool = True) -> dict[str, np.ndarray]:
        """The neighbour rows of the local problems of `agents` at once, (len(agents), M, ...) arrays by drone
        and neighbour slot: predictions as the radio delivered them and shifted by the right-hand rule, masks,
        stale-plan factors, planes (hard) and formation offsets."""
        A, M, H = len(agents), self.M, self.H
        chosen = [neighbors[i] for i in agents]
        rows, slots = pair_slots([len(ids) for ids in chosen])
        owners = agents[rows]
        others = np.concatenate([*chosen, np.zeros(0, int)])
        seen = predictions[others] if self.links is None else self.links.seen_pairs(owners, others, predictions)
        nbr = self._biased(predictions[owners, 1:], seen[:, 1:]) if biased else seen[:, 1:]
        table = {"nbr": np.zeros((A, M, H, 3)), "mask": np.zeros((A, M)), "scale": np.ones((A, M)),
                 "normal": None, "lower": None, "offset": None}
        table["nbr"][rows, slots], table["mask"][rows, slots] = nbr, 1.0
        if self.links is not None:
            stale = self.links.age[owners, others] > self.scenario.faults.stale_after
            table["scale"][rows, slots] = np.where(stale, self.stale_scale, 1.0)
        if self.hard:
            normal, lower = self.step_planes.rows(agents, self.Mp, self.buffer)
            table["normal"] = np.concatenate([normal, self.obstacle_rows[0][agents]], axis=1)
            table["lower"] = np.concatenate([lower, self.obstacle_rows[1][agents]], axis=1)
        if self.scenario.q_formation > 0:  # d_ij,ref, corrected for the right-hand shift of nbr
            offset = (true_refs[:, owners].transpose(1, 0, 2) - true_refs[:, others].transpose(1, 0, 2)
                      - (nbr - seen[:, 1:]))
            table["offset"] = np.zeros((A, M, H, 3))
            table["offset"][rows, slots] = offset
        for key in ("normal", "lower", "offset"):
            if table[key] is None:
                table[key] = [None] * A
        return table

    def solve(self, problems: list[LocalProblem]) -> list[LocalSolution]:
        """Solve the problems; dropped drones do not plan: their 'solution' is braking to a hover."""
        if not self.dropped.any():
            return self.executor.solve(problems)
        flying = [p for p in problems if not self.dropped[p.agent]]
        solved = iter(self.executor.solve(flying) if flying else [])
        return [self._braking(p) if self.dropped[p.agent] else next(solved) for p in problems]

    def _braking(self, prob: LocalProblem) -> LocalSolution:
        """The plan of a dropped drone: the model's braking input from its state (what the plant flies)."""
        states, inputs = braking(self.model, np.asarray(prob.x0, float), np.asarray(prob.u_prev, float), self.H)
        states, inputs = states[:, 0], inputs[:, 0]
        positions = self.model.positions(states, np.full(len(states), prob.altitude))
        return LocalSolution(agent=prob.agent, success=True, status="dropped", states=states,
                             inputs=inputs, positions=positions, J=0.0, P=0.0, Jhat=0.0,
                             solve_time_s=0.0, iterations=0)

    def accept(self, states: np.ndarray, solutions: list[LocalSolution]) -> tuple[np.ndarray, int, int]:
        """Adopt the solutions as the new plans; a failed solve, or with hard constraints a plan that is not
        `safe`, flies the fallback. Inputs to apply, fallbacks, and of those the unsafe plans rejected."""
        rejected = 0
        check = [r for r, sol in enumerate(solutions) if sol.success and not self.dropped[sol.agent]]
        if self.hard and check:
            safe = self.safe(np.array([solutions[r].agent for r in check]),
                             np.array([solutions[r].positions for r in check]))
            solutions = list(solutions)
            for r in np.array(check)[~safe]:
                solutions[r] = replace(solutions[r], success=False, status="unsafe")
            rejected = int(np.sum(~safe))
        inputs, failures = self.plans.accept(states, solutions)
        return inputs, failures, rejected


class FleetPlanner:
    """What the planners built on a Fleet share: their overrides, following a new reference, closing."""

    def __init__(self, **overrides):
        self.overrides = overrides
        self.fleet: Fleet | None = None

    def set_reference(self, reference: Reference) -> None:
        """Follow `reference` from now on (a re-assignment after a dropout, faults.py)."""
        self.fleet.set_reference(reference)

    def close(self) -> None:
        if self.fleet is not None:
            self.fleet.close()
            self.fleet = None
