"""Independent continuous-time safety check of a trajectory: collisions, obstacles, workspace, limits.

Between samples k and k+1 each agent follows its model's exact motion (double integrator: constant
acceleration; unicycle: constant speed and turn rate, an arc, plus a constant drift where the logged
ground velocity differs from the airspeed vector, i.e. wind; other models: cubic Hermite through the
sampled positions and velocities), evaluated at `substeps` sub-times. Between sub-times the closest
approach of the straight segment is taken, so a near miss between sub-samples is not lost. Where an
interval's end misses the next sample by more than CONTINUITY_TOL_M (a jump the model cannot fly, e.g. a
plant disturbance the log does not show), the trajectory is flagged as discontinuous. The checker
shares no code with the models or planners, so it catches their mistakes instead of repeating them.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError
from nbsdmpc.io.trajectory import EXPECTED_HEADER, Trajectory, read_csv

KINDS: tuple[str, ...] = ("collision", "obstacle", "workspace", "speed", "acceleration", "continuity")
CONTINUITY_TOL_M = 1e-3  # the CSV's 10 significant digits leave gaps of about 1e-7 m at 500 m
MODEL_COLUMNS: dict[str, tuple[str, ...]] = {
    "unicycle": ("heading", "speed", "turn_rate"),
    "double_integrator": ("ax", "ay", "az"),
}
OBSTACLE_SHAPES: tuple[str, ...] = ("sphere", "cylinder")
AXES: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class CheckSpec:
    """What 'safe' means for one run: model, step, separation, downwash, workspace, obstacles, limits."""

    model: str  # "unicycle" | "double_integrator" | anything else (then cubic Hermite interpolation)
    dt: float
    d_safe: float
    downwash: float  # c in Theta = diag(1, 1, c); ellipsoidal distance ||Theta^-1 (p_i - p_j)||
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    obstacles: tuple[dict, ...] = ()  # {"shape", "center", "radius", "velocity"} or a "path" of [t, x, y, z] rows
    # (linear between rows, held outside them) instead of center + velocity t; cylinders vertical, infinite in z
    v_max: float | None = None  # unicycle: |speed|; double_integrator: per axis |v|; other models: ||v||
    a_max: float | None = None  # double_integrator: per axis |a|
    substeps: int = 20  # sub-times per interval, both ends included
    tolerance: float = 1e-6

    def __post_init__(self) -> None:
        """Reject a spec that would make the check meaningless (why: fail loudly, not report 'ok')."""
        if int(self.substeps) != self.substeps or self.substeps < 10:
            raise ValueError(f"CheckSpec.substeps must be an integer >= 10, got {self.substeps}")
        for name in ("dt", "d_safe", "downwash"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"CheckSpec.{name} must be a positive number, got {getattr(self, name)}")
        if len(self.workspace_min) != 3 or len(self.workspace_max) != 3:
            raise ValueError("CheckSpec.workspace_min and workspace_max must have 3 coordinates")
        if not self.tolerance >= 0:
            raise ValueError(f"CheckSpec.tolerance must be >= 0, got {self.tolerance}")
        for i, obstacle in enumerate(self.obstacles):
            _Obstacle.from_dict(obstacle, f"CheckSpec.obstacles[{i}]")


@dataclass(frozen=True)
class Violation:
    """One broken rule at its worst moment: which agents, when, the value and the limit it broke."""

    kind: str  # one of KINDS
    agents: tuple[int, ...]
    t: float
    value: float  # collision: distance; obstacle: clearance; workspace: coordinate; speed/accel: magnitude;
    # continuity: the gap (m) between an interval's end and the next sample
    limit: float  # d_safe; 0; the bound broken; v_max / a_max; CONTINUITY_TOL_M
    detail: str = ""  # which obstacle, axis or quantity

    @property
    def severity(self) -> tuple[int, float]:
        """Sort key, smaller is worse: kind first (collision before others), then how far past the limit."""
        if self.kind in ("collision", "obstacle"):
            amount = self.value
        else:
            amount = -abs(self.value - self.limit)
        rank = KINDS.index(self.kind) if self.kind in KINDS else len(KINDS)
        return rank, amount

    def describe(self) -> str:
        """One readable line, e.g. 'collision: drones 3 and 17 at t = 12.34 s, 4.21 m apart (ellipsoidal), ...'."""
        who = f"drones {self.agents[0]} and {self.agents[1]}" if len(self.agents) == 2 else f"drone {self.agents[0]}"
        head = f"{self.kind}: {who} at t = {self.t:.2f} s, "
        if self.kind == "collision":
            return head + f"{self.value:.2f} m apart (ellipsoidal), d_safe {self.limit:.2f} m"
        if self.kind == "obstacle":
            return head + f"clearance {self.value:.2f} m to {self.detail} (inside it)"
        if self.kind == "workspace":
            side = "below the minimum" if self.value < self.limit else "above the maximum"
            return head + f"{self.detail} = {self.value:.2f} m, {side} {self.limit:.2f} m"
        if self.kind == "speed":
            return head + f"{self.detail} = {self.value:.2f} m/s, v_max {self.limit:.2f} m/s"
        if self.kind == "acceleration":
            return head + f"{self.detail} = {self.value:.2f} m/s^2, a_max {self.limit:.2f} m/s^2"
        if self.kind == "continuity":
            return head + f"{self.value:.3g} m from where the model's motion since the last sample ends"
        return head + f"{self.detail} {self.value:.4g}, limit {self.limit:.4g}"

    def to_dict(self) -> dict:
        """JSON-friendly form, with the readable line included."""
        return {
            "kind": self.kind,
            "agents": list(self.agents),
            "t": self.t,
            "value": self.value,
            "limit": self.limit,
            "detail": self.detail,
            "description": self.describe(),
        }


@dataclass(frozen=True)
class SafetyReport:
    """Result of a check: closest approach, who collided, obstacle clearance and every violation."""

    min_separation_m: float  # over all pairs and continuous time, ellipsoidal; inf if N == 1
    min_separation_pair: tuple[int, int] | None
    min_separation_t: float | None
    agents_in_collision: tuple[int, ...]  # agents that ever came closer than d_safe (ellipsoidal)
    collision_rate_pct: float  # 100 * len(agents_in_collision) / N
    n_collision_pairs: int
    min_obstacle_clearance_m: float  # distance to the nearest obstacle surface over time; inf if none
    violations: tuple[Violation, ...]  # sorted worst first

    @property
    def ok(self) -> bool:
        """True when nothing was violated."""
        return not self.violations

    def worst(self) -> Violation | None:
        """The most severe violation (collisions first, smallest distance), or None."""
        return min(self.violations, key=lambda v: v.severity) if self.violations else None

    def to_dict(self) -> dict:
        """JSON-friendly form (infinities become None)."""
        return {
            "ok": self.ok,
            "min_separation_m": _finite_or_none(self.min_separation_m),
            "min_separation_pair": list(self.min_separation_pair) if self.min_separation_pair else None,
            "min_separation_t": self.min_separation_t,
            "agents_in_collision": list(self.agents_in_collision),
            "collision_rate_pct": self.collision_rate_pct,
            "n_collision_pairs": self.n_collision_pairs,
            "min_obstacle_clearance_m": _finite_or_none(self.min_obstacle_clearance_m),
            "violations": [v.to_dict() for v in self.violations],
        }


@dataclass(frozen=True)
class _Obstacle:
    """An obstacle as arrays: shape, centre at t = 0, radius, velocity of the centre."""

    shape: str
    center: np.ndarray
    radius: float
    velocity: np.ndarray
    path: np.ndarray | None = None  # (P, 4) [t, x, y, z]

    def centers(self, times: np.ndarray) -> np.ndarray:
        """(T, 3) the centre at the given times."""
        if self.path is None:
            return self.center + self.velocity * times[:, None]
        return np.column_stack([np.interp(times, self.path[:, 0], self.path[:, a]) for a in (1, 2, 3)])

    @staticmethod
    def from_dict(d: dict, where: str) -> _Obstacle:
        """Parse one obstacle dict; ValueError naming `where` when it is malformed."""
        shape = d.get("shape") if isinstance(d, dict) else None
        if shape not in OBSTACLE_SHAPES:
            raise ValueError(f"{where}.shape must be one of {OBSTACLE_SHAPES}, got {shape!r}")
        center = np.asarray(d.get("center"), dtype=float)
        velocity = np.asarray(d.get("velocity", (0.0, 0.0, 0.0)), dtype=float)
        radius = float(d.get("radius", np.nan))
        if (center.shape != (3,) or velocity.shape != (3,) or not np.all(np.isfinite(center))
                or not np.all(np.isfinite(velocity)) or not math.isfinite(radius) or radius < 0):
            raise ValueError(f"{where} needs center [x, y, z], velocity [vx, vy, vz] and radius >= 0, got {d}")
        path = None if d.get("path") is None else np.asarray(d["path"], dtype=float)
        if path is not None and (path.ndim != 2 or path.shape[1] != 4 or len(path) == 0
                                 or not np.all(np.isfinite(path)) or np.any(np.diff(path[:, 0]) <= 0)):
            raise ValueError(f"{where}.path must be rows [t, x, y, z] with increasing t, got {d['path']}")
        return _Obstacle(shape, center, radius, velocity, path)

    @property
    def label(self) -> str:
        """Human name used in violation details, e.g. 'obstacle 2 (sphere)'."""
        return self.shape


class _WorstPerAgent:
    """Running per-agent minimum of a score with its time, tag and value (why: one violation per agent)."""

    def __init__(self, n: int) -> None:
        self.score = np.full(n, np.inf)
        self.t = np.zeros(n)
        self.tag = np.zeros(n, dtype=int)
        self.value = np.zeros(n)

    def update(self, score: np.ndarray, t: np.ndarray, tag: np.ndarray | int, value: np.ndarray) -> None:
        """Keep, per agent, whichever of the stored and the new score is smaller."""
        better = score < self.score
        self.score = np.where(better, score, self.score)
        self.t = np.where(better, t, self.t)
        self.tag = np.where(better, tag, self.tag)
        self.value = np.where(better, value, self.value)


class _PairTracker:
    """Closest approach over all pairs, plus the worst moment of every pair closer than d_safe."""

    def __init__(self, n: int, d_safe: float, tolerance: float) -> None:
        self.n, self.d_safe, self.tolerance = n, d_safe, tolerance
        self.best = (math.inf, None, None)  # (distance, (i, j), t)
        self.hits: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (pair keys, distance, t)

    def update(self, q: np.ndarray, times: np.ndarray) -> None:
        """Scan one piece: q (S, N, 3) sub-sample positions in Theta^-1-scaled coordinates at `times`."""
        if self.n < 2:
            return
        ref = q[len(q) // 2]
        disp = float(np.sqrt(np.max(np.sum((q - ref) ** 2, axis=-1))))
        tree = cKDTree(ref)
        nearest = float(tree.query(ref, k=2)[0][:, 1].min())
        # A pair closer than `reach` at some moment of the piece is within reach + 2 disp at `ref`.
        reach = max(self.d_safe, min(self.best[0], nearest))
        radius = reach + 2.0 * disp + 1e-9 * (1.0 + reach)
        pairs = tree.query_pairs(radius, output_type="ndarray")
        if len(pairs) == 0:
            return
        dist, when = _closest_approach(q[:, pairs[:, 0]] - q[:, pairs[:, 1]], times)
        i = int(np.argmin(dist))
        if dist[i] < self.best[0]:
            self.best = (float(dist[i]), (int(pairs[i, 0]), int(pairs[i, 1])), float(when[i]))
        hit = dist < self.d_safe - self.tolerance
        if hit.any():
            keys = pairs[hit, 0] * self.n + pairs[hit, 1]  # query_pairs gives intp
            self.hits.append((keys, dist[hit], when[hit]))

    def violations(self) -> list[Violation]:
        """One collision per pair at its worst moment, closest first."""
        if not self.hits:
            return []
        keys, dist, when = (np.concatenate(parts) for parts in zip(*self.hits))
        order = np.lexsort((dist, keys))
        keys, dist, when = keys[order], dist[order], when[order]
        first = np.concatenate([[True], keys[1:] != keys[:-1]])
        found = [
            Violation("collision", divmod(int(k), self.n), float(t), float(d), self.d_safe)
            for k, d, t in zip(keys[first], dist[first], when[first])
        ]
        return sorted(found, key=lambda v: v.value)


def interval_positions(traj: Trajectory, model: str, dt: float, k: int, s: np.ndarray) -> np.ndarray:
    """(len(s), N, 3) positions at times t_k + s, s in [0, dt], by the model's exact motion."""
    s = np.asarray(s)[:, None, None]
    p, v = traj.positions[k][None], traj.velocities[k][None]
    if model == "double_integrator":
        a = np.column_stack([traj.column(c)[k] for c in MODEL_COLUMNS[model]])[None]
        return p + v * s + 0.5 * a * s**2
    if model == "unicycle":
        heading, speed, turn = (traj.column(c)[k][None, :, None] for c in MODEL_COLUMNS[model])
        half = turn * s / 2.0
        arc = speed * s * np.sinc(half / np.pi)
        mid = heading + half
        # wind: the logged (ground) velocity minus the airspeed vector is a drift, constant over the step
        drift = v[..., :2] - speed * np.concatenate([np.cos(heading), np.sin(heading)], axis=-1)
        return np.concatenate([p[..., :1] + arc * np.cos(mid) + drift[..., :1] * s,
                               p[..., 1:2] + arc * np.sin(mid) + drift[..., 1:] * s,
                               np.broadcast_to(p[..., 2:], arc.shape)], axis=-1)
    return _hermite(p, v, traj.positions[k + 1][None], traj.velocities[k + 1][None], s / dt, dt)


def _hermite(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, tau: np.ndarray,
             dt: float) -> np.ndarray:
    """Cubic Hermite curve through (p0, v0) at tau = 0 and (p1, v1) at tau = 1 (the generic fallback)."""
    tau2, tau3 = tau**2, tau**3
    return ((2 * tau3 - 3 * tau2 + 1) * p0 + (tau3 - 2 * tau2 + tau) * dt * v0
            + (-2 * tau3 + 3 * tau2) * p1 + (tau3 - tau2) * dt * v1)


def _closest_approach(rel: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of rel (S, M, D): smallest norm along the polyline through the S points, and its time."""
    if len(rel) == 1:
        return np.sqrt(np.einsum("mi,mi->m", rel[0], rel[0])), np.full(rel.shape[1], float(times[0]))
    start, step = rel[:-1], rel[1:] - rel[:-1]
    step2 = np.einsum("smi,smi->sm", step, step)
    along = -np.einsum("smi,smi->sm", start, step)
    u = np.clip(along / np.maximum(step2, 1e-300), 0.0, 1.0)  # a zero step has along = 0: u = 0
    closest = start + u[..., None] * step
    dist = np.sqrt(np.einsum("smi,smi->sm", closest, closest))
    seg = np.argmin(dist, axis=0)
    cols = np.arange(rel.shape[1])
    when = times[seg] + u[seg, cols] * (times[seg + 1] - times[seg])
    return dist[seg, cols], when


def _pieces(traj: Trajectory, spec: CheckSpec, gaps: _WorstPerAgent):
    """Yield (times (S,), positions (S, N, 3)) for every interval, then the final sample on its own;
    gaps keeps each agent's largest miss between an interval's end and the next sample (as -score)."""
    s = np.linspace(0.0, spec.dt, int(spec.substeps))
    for k in range(traj.n_steps):
        pos = interval_positions(traj, spec.model, spec.dt, k, s)
        miss = np.linalg.norm(pos[-1] - traj.positions[k + 1], axis=1)
        gaps.update(-miss, np.full(len(miss), traj.t[k + 1]), 0, miss)
        yield traj.t[k] + s, pos
    yield traj.t[-1:], traj.positions[-1:]


def _update_obstacles(worst: _WorstPerAgent, obstacles: list[_Obstacle], pos: np.ndarray, times: np.ndarray) -> None:
    """Clearance of every agent to every obstacle surface over one piece (moving centres included)."""
    for idx, ob in enumerate(obstacles):
        rel = pos - ob.centers(times)[:, None, :]
        if ob.shape == "cylinder":
            rel = rel[..., :2]  # vertical axis, infinite in z: only the horizontal distance counts
        dist, when = _closest_approach(rel, times)
        worst.update(dist - ob.radius, when, idx, dist - ob.radius)


def _update_workspace(worst: _WorstPerAgent, spec: CheckSpec, pos: np.ndarray, times: np.ndarray) -> None:
    """Largest excursion of every agent outside the workspace box over one piece (polyline: vertices suffice)."""
    lo, hi = np.asarray(spec.workspace_min), np.asarray(spec.workspace_max)
    excess = np.maximum(lo - pos, pos - hi).transpose(1, 0, 2).reshape(pos.shape[1], -1)  # (N, S*3)
    flat = np.argmax(excess, axis=1)
    sub, axis = np.divmod(flat, 3)
    agents = np.arange(pos.shape[1])
    worst.update(-excess[agents, flat], times[sub], axis, pos[sub, agents, axis])


def _obstacle_violations(worst: _WorstPerAgent, obstacles: list[_Obstacle], tol: float) -> list[Violation]:
    """One obstacle violation per agent that entered an obstacle, at its deepest moment."""
    bad = np.flatnonzero(worst.score < -tol)
    return [Violation("obstacle", (int(i),), float(worst.t[i]), float(worst.value[i]), 0.0,
                      f"obstacle {worst.tag[i]} ({obstacles[worst.tag[i]].label})") for i in bad]


def _workspace_violations(worst: _WorstPerAgent, spec: CheckSpec, tol: float) -> list[Violation]:
    """One workspace violation per agent that left the box, at its farthest excursion."""
    found = []
    for i in np.flatnonzero(-worst.score > tol):
        axis, value = int(worst.tag[i]), float(worst.value[i])
        lo, hi = spec.workspace_min[axis], spec.workspace_max[axis]
        bound = float(lo) if value < lo else float(hi)
        found.append(Violation("workspace", (int(i),), float(worst.t[i]), value, bound, AXES[axis]))
    return found


def _limit_violations(kind: str, values: np.ndarray, names: tuple[str, ...], limit: float | None,
                      t: np.ndarray, tol: float) -> list[Violation]:
    """Worst sampled magnitude per agent of values (K+1, N, A) against limit (None: not checked)."""
    if limit is None:
        return []
    k1, n, width = values.shape
    flat = np.abs(values).transpose(1, 0, 2).reshape(n, -1)
    idx = np.argmax(flat, axis=1)
    worst = flat[np.arange(n), idx]
    return [Violation(kind, (int(i),), float(t[idx[i] // width]), float(worst[i]), float(limit),
                      names[idx[i] % width]) for i in np.flatnonzero(worst > limit + tol)]


def _sampled_limit_violations(traj: Trajectory, spec: CheckSpec) -> list[Violation]:
    """Speed and acceleration limits on the sampled columns, per the model's meaning of the limit."""
    tol = spec.tolerance
    if spec.model == "unicycle":
        return _limit_violations("speed", traj.column("speed")[..., None], ("|speed|",), spec.v_max, traj.t, tol)
    if spec.model == "double_integrator":
        accel = np.stack([traj.column(c) for c in MODEL_COLUMNS[spec.model]], axis=-1)
        return (_limit_violations("speed", traj.velocities, ("|vx|", "|vy|", "|vz|"), spec.v_max, traj.t, tol)
                + _limit_violations("acceleration", accel, ("|ax|", "|ay|", "|az|"), spec.a_max, traj.t, tol))
    speed = np.linalg.norm(traj.velocities, axis=-1)[..., None]
    return _limit_violations("speed", speed, ("||v||",), spec.v_max, traj.t, tol)


def _require_compatible(traj: Trajectory, spec: CheckSpec) -> None:
    """The trajectory has the model's columns and the spec's time step (ValueError otherwise)."""
    missing = [c for c in MODEL_COLUMNS.get(spec.model, ()) if c not in traj.extra_columns]
    if missing:
        raise ValueError(f'trajectory lacks column "{missing[0]}" needed by model "{spec.model}"')
    if traj.n_steps and not np.allclose(np.diff(traj.t), spec.dt, rtol=1e-6, atol=1e-9):
        raise ValueError(f"trajectory time step {traj.t[1] - traj.t[0]:g} s differs from CheckSpec.dt {spec.dt:g} s")


def check(traj: Trajectory, spec: CheckSpec) -> SafetyReport:
    """Check a trajectory against the spec in continuous time and report every violation."""
    _require_compatible(traj, spec)
    n = traj.n_agents
    obstacles = [_Obstacle.from_dict(d, f"obstacles[{i}]") for i, d in enumerate(spec.obstacles)]
    scale = np.array([1.0, 1.0, 1.0 / spec.downwash])
    pairs = _PairTracker(n, spec.d_safe, spec.tolerance)
    near_obstacle, outside = _WorstPerAgent(n), _WorstPerAgent(n)
    gaps = _WorstPerAgent(n)
    for times, pos in _pieces(traj, spec, gaps):
        pairs.update(pos * scale, times)
        _update_obstacles(near_obstacle, obstacles, pos, times)
        _update_workspace(outside, spec, pos, times)
    violations = (pairs.violations() + _obstacle_violations(near_obstacle, obstacles, spec.tolerance)
                  + _workspace_violations(outside, spec, spec.tolerance) + _sampled_limit_violations(traj, spec)
                  + [Violation("continuity", (int(i),), float(gaps.t[i]), float(gaps.value[i]), CONTINUITY_TOL_M)
                     for i in np.flatnonzero(gaps.value > CONTINUITY_TOL_M)])
    violations.sort(key=lambda v: v.severity)
    colliders = sorted({a for v in violations if v.kind == "collision" for a in v.agents})
    distance, pair, when = pairs.best
    return SafetyReport(
        min_separation_m=distance,
        min_separation_pair=pair,
        min_separation_t=when,
        agents_in_collision=tuple(colliders),
        collision_rate_pct=100.0 * len(colliders) / n,
        n_collision_pairs=sum(v.kind == "collision" for v in violations),
        min_obstacle_clearance_m=float(near_obstacle.score.min()),  # inf without obstacles
        violations=tuple(violations),
    )


def check_run(run_dir: str | os.PathLike) -> SafetyReport:
    """Check run_dir/trajectory.csv against the limits in run_dir/run.json."""
    run_dir = Path(run_dir)
    spec, n_agents = read_run_spec(run_dir / "run.json")
    csv_path = run_dir / "trajectory.csv"
    traj = read_csv(csv_path)
    _require_run_matches(csv_path, traj, spec, n_agents, run_dir / "run.json")
    return check(traj, spec)


def _require_run_matches(csv_path: Path, traj: Trajectory, spec: CheckSpec, n_agents: int, json_path: Path) -> None:
    """trajectory.csv agrees with run.json on agents, time step and model columns (InputError otherwise)."""
    if traj.n_agents != n_agents:
        raise InputError(f'{csv_path}: column "agent": {traj.n_agents} agents; expected {n_agents} '
                         f'(key "n_agents" of {json_path})')
    missing = [c for c in MODEL_COLUMNS.get(spec.model, ()) if c not in traj.extra_columns]
    if missing:
        wanted = ",".join((EXPECTED_HEADER,) + MODEL_COLUMNS[spec.model])
        raise InputError(f'{csv_path}: column "{missing[0]}" missing; expected header starting {wanted} '
                         f'for model "{spec.model}"')
    if traj.n_steps and not np.allclose(np.diff(traj.t), spec.dt, rtol=1e-6, atol=1e-9):
        raise InputError(f'{csv_path}: column "t": time step {traj.t[1] - traj.t[0]:g} s; '
                         f'expected {spec.dt:g} s (key "dt" of {json_path})')


def read_run_spec(path: str | os.PathLike) -> tuple[CheckSpec, int]:
    """The CheckSpec and agent count described by run.json; InputError naming the key when malformed."""
    return run_spec(_read_json(Path(path)), Path(path))


def run_spec(data: dict, path: Path) -> tuple[CheckSpec, int]:
    """The CheckSpec and agent count of a run.json's contents `data` (read from `path`, named in errors)."""
    model = data.get("model")
    if "model" not in data or not isinstance(model, str) or not model:
        raise InputError(_key_message(path, "model", data, "a model name string"))
    n_agents = data.get("n_agents")
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
        raise InputError(_key_message(path, "n_agents", data, "an integer >= 1"))
    workspace = _dict(path, data, "workspace")
    limits = _dict(path, data, "limits")
    lo, hi = _vector3(path, workspace, "min", "workspace.min"), _vector3(path, workspace, "max", "workspace.max")
    if any(a > b for a, b in zip(lo, hi)):
        raise InputError(f'{path}: key "workspace": min {list(lo)} exceeds max {list(hi)}; expected min <= max')
    spec = CheckSpec(
        model=model,
        dt=_positive(path, data, "dt"),
        d_safe=_positive(path, data, "d_safe"),
        downwash=_positive(path, data, "downwash"),
        workspace_min=lo,
        workspace_max=hi,
        obstacles=_obstacles(path, data),
        v_max=_positive(path, limits, "v_max", "limits.v_max", optional=True),
        a_max=_positive(path, limits, "a_max", "limits.a_max", optional=True),
    )
    return spec, n_agents


def _read_json(path: Path) -> dict:
    """run.json as a dict (InputError when unreadable, not JSON or not an object)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc}); expected the run's run.json") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        reason = str(exc).replace("\n", " ")
        raise InputError(f"{path}: not valid JSON ({reason}); expected a JSON object") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: top level is {type(data).__name__}; expected a JSON object")
    return data


def _key_message(path: Path, key: str, table: dict, expected: str, name: str | None = None) -> str:
    """'run.json: key "k" missing; expected ...' or '... is <value>; expected ...' (one line)."""
    name = name or key
    if key not in table:
        return f'{path}: key "{name}" missing; expected {expected}'
    return f'{path}: key "{name}" is {json.dumps(table[key])}; expected {expected}'


def _is_number(value: object) -> bool:
    """A finite int or float, not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive(path: Path, table: dict, key: str, name: str | None = None, optional: bool = False) -> float | None:
    """table[key] as a positive float; None when optional and absent or null."""
    if optional and table.get(key) is None:
        return None
    value = table.get(key)
    if not (_is_number(value) and value > 0):
        raise InputError(_key_message(path, key, table, "a positive number", name))
    return float(value)


def _dict(path: Path, table: dict, key: str) -> dict:
    """table[key], required to be a JSON object."""
    value = table.get(key)
    if not isinstance(value, dict):
        raise InputError(_key_message(path, key, table, "a JSON object"))
    return value


def _vector3(path: Path, table: dict, key: str, name: str) -> tuple[float, float, float]:
    """table[key] as three numbers."""
    value = table.get(key)
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(x) for x in value)):
        raise InputError(_key_message(path, key, table, "a list of 3 numbers [x, y, z]", name))
    return float(value[0]), float(value[1]), float(value[2])


def _obstacles(path: Path, data: dict) -> tuple[dict, ...]:
    """The obstacle list, each checked for shape, center, radius and (optional, default 0) velocity."""
    items = data.get("obstacles")
    if not isinstance(items, list):
        raise InputError(_key_message(path, "obstacles", data, "a list of obstacle objects"))
    parsed = []
    for i, item in enumerate(items):
        name = f"obstacles[{i}]"
        if not isinstance(item, dict):
            raise InputError(f'{path}: key "{name}" is {json.dumps(item)}; '
                             f"expected an object with shape, center, radius")
        if item.get("shape") not in OBSTACLE_SHAPES:
            raise InputError(_key_message(path, "shape", item, '"sphere" or "cylinder"', f"{name}.shape"))
        center = _vector3(path, item, "center", f"{name}.center")
        velocity = _vector3(path, item, "velocity", f"{name}.velocity") if "velocity" in item else (0.0, 0.0, 0.0)
        radius = item.get("radius")
        if not (_is_number(radius) and radius >= 0):
            raise InputError(_key_message(path, "radius", item, "a number >= 0", f"{name}.radius"))
        entry = {"shape": item["shape"], "center": list(center), "radius": float(radius), "velocity": list(velocity)}
        if "path" in item:
            rows = item["path"]
            ok = isinstance(rows, list) and rows and all(
                isinstance(r, list) and len(r) == 4 and all(_is_number(x) for x in r) for r in rows)
            if not ok or any(b[0] <= a[0] for a, b in zip(rows, rows[1:])):
                raise InputError(_key_message(path, "path", item, "rows [t, x, y, z] with increasing t",
                                              f"{name}.path"))
            entry["path"] = [[float(x) for x in r] for r in rows]
        parsed.append(entry)
    return tuple(parsed)


def _finite_or_none(value: float) -> float | None:
    """JSON has no infinity: None stands for 'no pair / no obstacle'."""
    return value if math.isfinite(value) else None
