"""Load and validate scenario files (TOML, DESIGN section 4.3) into a frozen `Scenario`.

Every problem is reported as one InputError line `FILE: KEY: expected ..., got ...` before any solve:
unknown keys (with a did-you-mean), wrong types, NaN/inf, out-of-range numbers, and inconsistencies
(starts outside the workspace or closer than d_safe, targets outside the workspace, formations that
spin faster than the speed limit, a planar model asked to change altitude, ...).
"""

from __future__ import annotations

import copy

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from nbsdmpc.errors import InputError, did_you_mean
from nbsdmpc.models import MODELS, Model, make_model
from nbsdmpc.problem import patterns
from nbsdmpc.problem.assignment import METHODS as ASSIGNMENT_METHODS
from nbsdmpc.problem.disturbance import Wind
from nbsdmpc.problem.faults import Dropout, Faults

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"  # the built-ins, as a wheel installs them
if not SCENARIO_DIR.is_dir():  # a source checkout or an editable install: the repository's scenarios/
    SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
PROFILES = ("smooth", "linear", "step")
OBSTACLE_SHAPES = ("sphere", "cylinder")
DEFAULT_R = {"unicycle": (0.1, 1.0), "double_integrator": (1.0, 1.0, 1.0)}
MAX_HORIZON = 500  # the NLP is built with H copies of the dynamics: beyond this, minutes just to build
REASSIGN_STREAM = 0x52454153  # "REAS": the random stream of the closed formations (faults.reassign)
JITTER_STREAM = 0x4A495454  # "JITT": the random stream of the start jitter (agents.start.jitter)
MAX_STEPS = 200_000  # duration / dt: beyond this a run would not finish in any reasonable time


@dataclass(frozen=True)
class Keyframe:
    """A formation to be complete at time `at` (slots at zero rotation), held `hold` s before moving on."""

    at: float
    pattern: str
    slots: np.ndarray  # (N, 3)
    center: np.ndarray  # (3,) rotation centre
    spin: float  # rad/s about the vertical axis through `center`
    hold: float
    profile: str  # how the reference moves into this formation: smooth | linear | step
    closed: tuple[np.ndarray, ...] = ()  # faults.reassign: the pattern for N-1, N-2, ... drones

    def slots_for(self, n: int) -> np.ndarray:
        """(n, 3) this formation's slots for n drones: all of them, or the closed pattern for fewer."""
        return self.slots if n == len(self.slots) else self.closed[len(self.slots) - n - 1]


@dataclass(frozen=True)
class Obstacle:
    shape: str  # sphere | cylinder (vertical, infinite in z)
    center: np.ndarray  # at t = 0
    radius: float
    velocity: np.ndarray
    path: np.ndarray | None = None  # (P, 4) rows [t, x, y, z]: a scripted path, linear between rows

    def at(self, times) -> np.ndarray:
        """(T, 3) centre at the given times: on the path (held before its first and after its last
        row), else center + velocity t."""
        times = np.atleast_1d(np.asarray(times, float))
        if self.path is None:
            return self.center + np.outer(times, self.velocity)
        return np.column_stack([np.interp(times, self.path[:, 0], self.path[:, a]) for a in (1, 2, 3)])

    def to_dict(self) -> dict:
        out = {"shape": self.shape, "center": self.center.tolist(), "radius": self.radius,
               "velocity": self.velocity.tolist()}
        return out if self.path is None else {**out, "path": self.path.tolist()}


@dataclass(frozen=True)
class Energy:
    """Parameters of the multirotor power model in `metrics.py`."""

    mass: float  # kg
    hover_power: float  # W
    drag: float  # N s^2 / m^2: parasitic drag force = drag * |v|^2


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    source: str  # the file it came from, for messages
    model_name: str
    dt: float
    horizon: int
    duration: float
    seed: int
    limits: dict
    d_safe: float
    downwash: float
    workspace_min: np.ndarray
    workspace_max: np.ndarray
    starts: np.ndarray  # (N, 3)
    show: tuple[Keyframe, ...]
    assignment: str
    obstacles: tuple[Obstacle, ...]
    energy: Energy
    q: float  # tracking weight
    r: tuple[float, ...]  # input weights, R = diag(r)
    q_formation: float  # q_f, formation keeping with the neighbours (seed 000), 0 = off
    beta: float  # temporal alignment with the show's schedule (seed 003), 0 = off
    goal_tolerance: float  # m: a drone has arrived when this close to its reference
    planner: dict = field(default_factory=dict)  # raw [planner.NAME] tables, validated by each planner
    wind: Wind | None = None  # [wind]: disturbance on the plant (nbsdmpc/problem/disturbance.py), None = calm
    faults: Faults = Faults()  # [faults]: dropouts and communication loss (nbsdmpc/problem/faults.py)

    @property
    def n_agents(self) -> int:
        return len(self.starts)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def make_model(self) -> Model:
        return make_model(self.model_name, self.dt, self.limits)

    def planner_settings(self, name: str) -> dict:
        return dict(self.planner.get(name, {}))


# ---------------------------------------------------------------- public API

def resolve(name_or_path: str | Path) -> Path:
    """The file of a built-in scenario name or a path; InputError when neither exists."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise InputError(f"{path}: no such scenario file")
        return path
    builtin = SCENARIO_DIR / f"{name_or_path}.toml"
    if builtin.is_file():
        return builtin
    names = builtin_names()
    raise InputError(
        f"{name_or_path}: not a scenario file nor a built-in scenario{did_you_mean(str(name_or_path), names)}; "
        f"built-in: {', '.join(names)}"
    )


def builtin_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def shown(source: str) -> str:
    """A scenario's source as reports print it: a built-in as scenarios/<name>.toml, not this machine's path."""
    return source.replace(str(SCENARIO_DIR), "scenarios")


def load(name_or_path: str | Path, *, n_agents: int | None = None, seed: int | None = None,
         density: float | None = None, assignment: str | None = None, scaled: bool = False,
         jitter: float | None = None) -> Scenario:
    """Read, validate and resolve a scenario; `n_agents` / `seed` / `density` (workspace.density) /
    `assignment` (assignment.method) / `jitter` (agents.start.jitter, m) override the file's values.
    `scaled` with `n_agents`: the show grown to the new fleet size at constant slot spacing (`scaled_table`)."""
    path = resolve(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    source = str(path)
    if scaled and n_agents is not None:
        raw, source = scaled_legs(raw, n_agents, source, seed), f"{path} (scaled to N = {n_agents})"
    if jitter is not None and isinstance(raw.get("agents"), dict) and isinstance(raw["agents"].get("start"), dict):
        raw = {**raw, "agents": {**raw["agents"], "start": {**raw["agents"]["start"], "jitter": jitter}}}
    return from_dict(raw, source=source, n_agents=n_agents, seed=seed, density=density, assignment=assignment)


def scaled_legs(raw: dict, n: int, source: str, seed: int | None) -> dict:
    """`scaled_table`, with the duration lengthened where the grown legs arrive later than the keyframes say
    (the reference slows legs that would be faster than its speed, `reference.py`): the run keeps, after the
    reference's last arrival, the time the file leaves after its own."""
    from nbsdmpc.problem.reference import build

    file_end = build(from_dict(raw, source=source, seed=seed)).final_arrival
    grown = scaled_table(raw, n)
    end = build(from_dict(grown, source=f"{source} (scaled to N = {n})", n_agents=n, seed=seed)).final_arrival
    needed = end + max(raw["duration"] - file_end, 0.0)
    if needed > grown["duration"]:  # in whole control steps
        grown["duration"] = math.ceil(needed / raw["dt"] - 1e-9) * raw["dt"]
    return grown


SCALED_LENGTHS = ("radius", "spacing", "length", "offset", "gap")  # formation keys that grow with the fleet


def scaled_table(raw: dict, n: int) -> dict:
    """The scenario table grown from its `agents.count` to n drones at constant slot spacing: the formations'
    lengths (SCALED_LENGTHS) and the workspace's horizontal extent times f = n / count, every
    leg's flight time times f (holds kept), spins divided by f. Slots along a curve (star, circle, spiral,
    line) stay as far apart and drones fly as fast as in the file, so the problems each drone solves stay
    alike as N grows: scaling at constant density, as `nbsdmpc bench` measures it."""
    raw = copy.deepcopy(raw)
    factor = n / raw["agents"]["count"]
    for corner in ("min", "max"):
        raw["workspace"][corner][:2] = [v * factor for v in raw["workspace"][corner][:2]]
    keys = raw.get("show", [])
    for formation in [raw["agents"]["start"]] + [key["formation"] for key in keys]:
        for name in SCALED_LENGTHS:
            if name in formation:
                formation[name] *= factor
        if "spin" in formation:  # the outermost slot keeps its speed
            formation["spin"] /= factor
    end, new_end = 0.0, 0.0  # the previous leg's end (arrival + hold) in the file and scaled
    for key in keys:
        leg = key["at"] - end
        end = key["at"] + key.get("hold", 0.0)
        key["at"] = new_end + leg * factor
        new_end = key["at"] + key.get("hold", 0.0)
    raw["duration"] = new_end + (raw["duration"] - end)
    return raw


def from_dict(raw: dict, *, source: str = "<scenario>", n_agents: int | None = None,
              seed: int | None = None, density: float | None = None, assignment: str | None = None) -> Scenario:
    """Validate a parsed scenario table (the same rules as files); overrides as in `load`."""
    return _Reader(source).scenario(_overridden(raw, density, assignment), n_agents, seed)


def _overridden(raw: dict, density: float | None, assignment: str | None) -> dict:
    """The table with workspace.density / assignment.method replaced (validated with the file's rules)."""
    out = dict(raw)
    if density is not None and isinstance(raw.get("workspace"), dict):
        out["workspace"] = {**raw["workspace"], "density": density}
    if assignment is not None:
        out["assignment"] = {**(raw["assignment"] if isinstance(raw.get("assignment"), dict) else {}),
                             "method": assignment}
    return out


# ---------------------------------------------------------------- validation

TOP_KEYS = ("name", "description", "model", "dt", "horizon", "duration", "seed", "goal_tolerance", "limits",
            "safety", "workspace", "agents", "show", "assignment", "obstacles", "energy", "cost", "planner",
            "wind", "faults")


class _Reader:
    """Typed access to TOML tables that raises one-line InputErrors naming file and key."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str) -> InputError:
        return InputError(f"{self.source}: {key}: {message}")

    # -- primitive readers
    def table(self, parent: dict, key: str, where: str, allowed: tuple[str, ...], required: bool = False) -> dict:
        full = f"{where}{key}"
        if key not in parent:
            if required:
                raise self.fail(full, "missing; expected a table")
            return {}
        value = parent[key]
        if not isinstance(value, dict):
            raise self.fail(full, f"expected a table, got {_show(value)}")
        self.keys(value, allowed, full + ".")
        return value

    def keys(self, table: dict, allowed: tuple[str, ...] | list[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                raise self.fail(f"{where}{key}", f"unknown key{did_you_mean(key, allowed)}; "
                                f"expected one of {', '.join(allowed)}")

    def number(self, table: dict, key: str, where: str, default: float | None = None, *, low: float = -math.inf,
               high: float = math.inf, strict: bool = False) -> float:
        full = f"{where}{key}"
        if key not in table:
            if default is None:
                raise self.fail(full, "missing; expected a number")
            return float(default)
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(full, f"expected a number, got {_show(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(full, f"expected a finite number, got {value}")
        too_low = value <= low if strict else value < low
        if too_low or value > high:
            bound = f"> {low:g}" if strict else f">= {low:g}"
            span = bound if high == math.inf else f"{bound} and <= {high:g}"
            raise self.fail(full, f"expected a number {span}, got {value:g}")
        return value

    def integer(self, table: dict, key: str, where: str, default: int | None = None, *, low: int = 0,
                high: int = 10**9) -> int:
        full = f"{where}{key}"
        if key not in table:
            if default is None:
                raise self.fail(full, "missing; expected an integer")
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(full, f"expected an integer, got {_show(value)}")
        if not low <= value <= high:
            raise self.fail(full, f"expected an integer >= {low} and <= {high}, got {value}")
        return value

    def string(self, table: dict, key: str, where: str, default: str | None = None,
               choices: tuple[str, ...] | None = None) -> str:
        full = f"{where}{key}"
        if key not in table:
            if default is None:
                raise self.fail(full, "missing; expected a string")
            return default
        value = table[key]
        if not isinstance(value, str):
            raise self.fail(full, f"expected a string, got {_show(value)}")
        if choices is not None and value not in choices:
            raise self.fail(full, f'unknown value "{value}"{did_you_mean(value, choices)}; '
                            f"expected one of {', '.join(choices)}")
        return value

    def vector(self, table: dict, key: str, where: str, default=None, length: int = 3) -> np.ndarray:
        full = f"{where}{key}"
        if key not in table:
            if default is None:
                raise self.fail(full, f"missing; expected a list of {length} numbers")
            return np.asarray(default, float)
        value = table[key]
        ok = isinstance(value, list) and len(value) == length and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not ok:
            raise self.fail(full, f"expected a list of {length} numbers, got {_show(value)}")
        arr = np.asarray(value, float)
        if not np.all(np.isfinite(arr)):
            raise self.fail(full, f"expected finite numbers, got {value}")
        return arr

    # -- the scenario
    def scenario(self, raw: dict, n_override: int | None, seed_override: int | None) -> Scenario:
        self.keys(raw, TOP_KEYS, "")
        name = self.string(raw, "name", "", default=Path(self.source).stem)
        description = self.string(raw, "description", "", default="")
        model_name = self.string(raw, "model", "", choices=tuple(MODELS))
        dt = self.number(raw, "dt", "", low=0.0, high=60.0, strict=True)
        horizon = self.integer(raw, "horizon", "", low=1, high=MAX_HORIZON)
        duration = self.number(raw, "duration", "", low=dt, high=1e6)
        if duration / dt > MAX_STEPS:
            raise self.fail("duration", f"{duration:g} s at dt {dt:g} s is {duration / dt:.3g} control steps; "
                            f"expected at most {MAX_STEPS}")
        seed = seed_override if seed_override is not None else self.integer(raw, "seed", "", default=0,
                                                                            high=2**32 - 1)
        limits = self.limits(raw, model_name)
        model = make_model(model_name, dt, limits)

        safety = self.table(raw, "safety", "", ("d_safe", "downwash"), required=True)
        d_safe = self.number(safety, "d_safe", "safety.", low=0.0, strict=True)
        downwash = self.number(safety, "downwash", "safety.", default=1.0, low=0.0, strict=True)
        goal_tolerance = self.number(raw, "goal_tolerance", "", default=0.05, low=0.0, strict=True)

        ws_min, ws_max = self.workspace(raw)
        agents = self.table(raw, "agents", "", ("count", "start"), required=True)
        file_count = self.integer(agents, "count", "agents.", low=1, high=100_000)
        n = file_count if n_override is None else n_override
        if n < 1:
            raise InputError(f"{self.source}: agents.count: expected at least 1 agent, got {n}")
        if n != file_count and description:  # the file's text speaks of its own fleet
            description = f"{description} (here with N = {n} drones instead of the file's {file_count})"
        scale = self.workspace_scale(raw, n, file_count)
        center = (ws_min + ws_max) / 2
        ws_min, ws_max = center + (ws_min - center) * scale, center + (ws_max - center) * scale
        ws_min, ws_max = self.workspace_density(raw, n, center, ws_min, ws_max)
        rng = np.random.default_rng(seed)
        ctx = _PatternContext(n, rng, center, ws_min, ws_max, d_safe)

        starts, extra = self.formation(agents, "start", "agents.", ctx, extras=("jitter",))
        show = self.show(raw, ctx, duration)
        jitter = self.number(extra, "jitter", "agents.start.", default=0.0, low=0.0, high=1e6)
        if jitter > 0:  # a stream of its own, so the patterns draw the same slots with and without jitter
            starts = jittered(starts, jitter, np.random.default_rng((seed, JITTER_STREAM)), model.planar, d_safe,
                              downwash, ws_min, ws_max)
        assignment = self.table(raw, "assignment", "", ("method",))
        method = self.string(assignment, "method", "assignment.", default="hungarian",
                             choices=ASSIGNMENT_METHODS)
        obstacles = self.obstacles(raw)
        energy = self.energy(raw)
        q, r, q_formation, beta = self.cost(raw, model)
        from nbsdmpc.planners.base import check_settings, planner_names  # built-in planners plus entry-point plug-ins
        planner = self.table(raw, "planner", "", tuple(planner_names()))
        for key, value in planner.items():
            if not isinstance(value, dict):
                raise self.fail(f"planner.{key}", f"expected a table, got {_show(value)}")
        check_settings(planner, self.source)

        faults = self.faults(raw, n, duration)
        if faults.reassign:
            show = self.closed_show(raw, show, ctx, len(faults.dropouts), seed)
        scenario = Scenario(
            name=name, description=description, source=self.source, model_name=model_name, dt=dt,
            horizon=horizon, duration=duration, seed=seed, limits=model.limits, d_safe=d_safe,
            downwash=downwash, workspace_min=ws_min, workspace_max=ws_max, starts=starts, show=show,
            assignment=method, obstacles=obstacles, energy=energy, q=q, r=r, q_formation=q_formation, beta=beta, goal_tolerance=goal_tolerance,
            planner=planner, wind=self.wind(raw, model), faults=faults,
        )
        _Consistency(self, scenario, model).check()
        return scenario

    def limits(self, raw: dict, model_name: str) -> dict:
        specs = MODELS[model_name].LIMITS
        table = self.table(raw, "limits", "", tuple(specs))
        limits = {key: self.number(table, key, "limits.", default=spec.default, low=spec.low, high=spec.high,
                                   strict=spec.strict) for key, spec in specs.items()}
        for low, high in MODELS[model_name].ORDERED:  # bounds of one quantity: crossed ones leave no input
            if limits[low] > limits[high]:
                raise self.fail(f"limits.{low}", f"expected {low} <= {high} ({limits[high]:g}), got {limits[low]:g}")
        return limits

    def workspace(self, raw: dict) -> tuple[np.ndarray, np.ndarray]:
        ws = self.table(raw, "workspace", "", ("min", "max", "scale", "density"), required=True)
        lo = self.vector(ws, "min", "workspace.")
        hi = self.vector(ws, "max", "workspace.")
        for axis, name in enumerate("xyz"):
            if lo[axis] >= hi[axis]:
                raise self.fail("workspace.max", f"expected max > min on every axis; {name}: min {lo[axis]:g}, "
                                f"max {hi[axis]:g}")
        return lo, hi

    def workspace_scale(self, raw: dict, n: int, file_count: int) -> float:
        """'cbrt': the box grows about its centre with (N / count)^(1/3), keeping the density."""
        mode = self.string(raw["workspace"], "scale", "workspace.", default="none", choices=("none", "cbrt"))
        return (n / file_count) ** (1 / 3) if mode == "cbrt" else 1.0

    def workspace_density(self, raw: dict, n: int, center: np.ndarray, lo: np.ndarray,
                          hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """'density' (drones/m^3): a cube of N / density m^3 about the box's centre, instead of min/max."""
        if "density" not in raw["workspace"]:
            return lo, hi
        density = self.number(raw["workspace"], "density", "workspace.", low=0.0, high=1e6, strict=True)
        half = (n / density) ** (1 / 3) / 2
        return center - half, center + half

    def formation(self, parent: dict, key: str, where: str, ctx: "_PatternContext",
                  extras: tuple[str, ...] = ("spin",)) -> tuple[np.ndarray, dict]:
        """The slots of the pattern table parent[key], and its `extras` keys (not the pattern's own)."""
        full = f"{where}{key}"
        if key not in parent:
            raise self.fail(full, "missing; expected a table like { pattern = \"grid\", spacing = 10.0 }")
        spec = parent[key]
        if not isinstance(spec, dict):
            raise self.fail(full, f"expected a table like {{ pattern = \"grid\" }}, got {_show(spec)}")
        params = dict(spec)
        pattern = params.pop("pattern", None)
        if pattern is None:
            raise self.fail(f"{full}.pattern", f"missing; expected one of {', '.join(patterns.PATTERNS)}")
        if not isinstance(pattern, str) or pattern not in patterns.PATTERNS:
            raise self.fail(f"{full}.pattern", f'unknown pattern "{pattern}"'
                            f"{did_you_mean(str(pattern), patterns.PATTERNS)}; expected one of "
                            f"{', '.join(patterns.PATTERNS)}")
        extra = {k: params.pop(k) for k in extras if k in params}
        try:
            slots = patterns.slots(pattern, ctx.n, params, rng=ctx.rng, center=ctx.center,
                                   workspace_min=ctx.ws_min, workspace_max=ctx.ws_max, d_safe=ctx.d_safe,
                                   base_dir=None if self.source.startswith("<") else Path(self.source).parent)
        except InputError as exc:
            raise InputError(f"{self.source}: {full}.{exc}") from None
        return np.asarray(slots, float), extra

    def show(self, raw: dict, ctx: "_PatternContext", duration: float) -> tuple[Keyframe, ...]:
        entries = raw.get("show")
        if not isinstance(entries, list) or not entries:
            raise self.fail("show", "expected one or more [[show]] keyframes")
        frames, last_at = [], -math.inf
        for index, entry in enumerate(entries):
            where = f"show[{index}]."
            if not isinstance(entry, dict):
                raise self.fail(f"show[{index}]", f"expected a table, got {_show(entry)}")
            self.keys(entry, ("at", "formation", "hold", "profile"), where)
            at = self.number(entry, "at", where, low=0.0, high=duration)
            if at <= last_at:
                raise self.fail(f"{where}at", f"expected keyframe times to increase, got {at:g} after {last_at:g}")
            last_at = at
            slots, extra = self.formation(entry, "formation", where, ctx)
            spin = self.number(extra, "spin", f"{where}formation.", default=0.0, low=-10.0, high=10.0)
            frames.append(Keyframe(
                at=at, pattern=str(entry["formation"]["pattern"]), slots=slots,
                center=_formation_center(entry["formation"], ctx.center), spin=spin,
                hold=self.number(entry, "hold", where, default=0.0, low=0.0, high=duration),
                profile=self.string(entry, "profile", where, default="smooth", choices=PROFILES),
            ))
        return tuple(frames)

    def closed_show(self, raw: dict, show: tuple[Keyframe, ...], ctx: "_PatternContext", dropouts: int,
                    seed: int) -> tuple[Keyframe, ...]:
        """The keyframes with their patterns for N-1 .. N-dropouts drones (faults.reassign), each drawn
        with its own random stream so the full show stays as it is without reassign."""
        closed = [[] for _ in show]
        for m in range(1, min(dropouts, ctx.n - 1) + 1):
            fewer = dataclasses.replace(ctx, n=ctx.n - m, rng=np.random.default_rng([seed, REASSIGN_STREAM, m]))
            for index, entry in enumerate(raw["show"]):
                try:
                    closed[index].append(self.formation(entry, "formation", f"show[{index}].", fewer)[0])
                except InputError as exc:
                    raise InputError(f"{exc} (the formation closed for {fewer.n} drones, faults.reassign = true; "
                                     "expected a pattern that fits any number of drones)") from None
        return tuple(dataclasses.replace(frame, closed=tuple(c)) for frame, c in zip(show, closed))

    def obstacles(self, raw: dict) -> tuple[Obstacle, ...]:
        entries = raw.get("obstacles", [])
        if not isinstance(entries, list):
            raise self.fail("obstacles", "expected [[obstacles]] tables")
        result = []
        for index, entry in enumerate(entries):
            where = f"obstacles[{index}]."
            if not isinstance(entry, dict):
                raise self.fail(f"obstacles[{index}]", f"expected a table, got {_show(entry)}")
            self.keys(entry, ("shape", "center", "radius", "velocity", "path"), where)
            path = self.path(entry, where)
            result.append(Obstacle(
                shape=self.string(entry, "shape", where, default="sphere", choices=OBSTACLE_SHAPES),
                center=path[0, 1:] if path is not None else self.vector(entry, "center", where),
                radius=self.number(entry, "radius", where, low=0.0, strict=True),
                velocity=self.vector(entry, "velocity", where, default=(0.0, 0.0, 0.0)),
                path=path,
            ))
        return tuple(result)

    def path(self, entry: dict, where: str) -> np.ndarray | None:
        """An obstacle's scripted path: rows [t, x, y, z] with increasing t, instead of center/velocity."""
        if "path" not in entry:
            return None
        for key in ("center", "velocity"):
            if key in entry:
                raise self.fail(f"{where}{key}", "expected either path or center (+ velocity), not both")
        rows = entry["path"]
        if not isinstance(rows, list) or not rows:
            raise self.fail(f"{where}path", f"expected a list of [t, x, y, z] rows, got {_show(rows)}")
        path = np.array([self.vector({"row": row}, "row", f"{where}path[{i}].", length=4)
                         for i, row in enumerate(rows)])
        if np.any(np.diff(path[:, 0]) <= 0):
            raise self.fail(f"{where}path", "expected the rows' times t to increase")
        return path

    def energy(self, raw: dict) -> Energy:
        table = self.table(raw, "energy", "", ("mass", "hover_power", "drag"))
        return Energy(
            mass=self.number(table, "mass", "energy.", default=1.0, low=0.0, strict=True),
            hover_power=self.number(table, "hover_power", "energy.", default=150.0, low=0.0),
            drag=self.number(table, "drag", "energy.", default=0.02, low=0.0),
        )

    def cost(self, raw: dict, model: Model) -> tuple[float, tuple[float, ...], float, float]:
        table = self.table(raw, "cost", "", ("q", "r", "formation", "temporal"))
        q = self.number(table, "q", "cost.", default=1.0, low=0.0, strict=True)
        r = self.vector(table, "r", "cost.", default=DEFAULT_R[model.name], length=model.nu)
        if np.any(r < 0):
            raise self.fail("cost.r", f"expected weights >= 0, got {r.tolist()}")
        q_formation = self.number(table, "formation", "cost.", default=0.0, low=0.0)
        beta = self.number(table, "temporal", "cost.", default=0.0, low=0.0)
        return q, tuple(float(v) for v in r), q_formation, beta


    def wind(self, raw: dict, model: Model) -> Wind | None:
        """The [wind] table: mean `speed` [x, y, z], `gust` std, `gust_time`, `max` |w| below v_max."""
        if "wind" not in raw:
            return None
        table = self.table(raw, "wind", "", ("speed", "gust", "gust_time", "max"))
        top = self.number(table, "max", "wind.", default=Wind.max, low=0.0, high=50.0, strict=True)
        speed = self.vector(table, "speed", "wind.", default=Wind.speed)
        if model.planar and speed[2] != 0:
            raise self.fail("wind.speed", f"the {model.name} flies at a fixed altitude; expected a vertical "
                            f"component 0, got {speed[2]:g}")
        if np.linalg.norm(speed) > top:
            raise self.fail("wind.speed", f"|speed| {np.linalg.norm(speed):.3g} m/s exceeds wind.max {top:g} m/s")
        if top >= model.v_max:
            raise self.fail("wind.max", f"expected less than limits.v_max {model.v_max:g} m/s (the drones "
                            f"must be able to hold position), got {top:g}")
        return Wind(speed=tuple(float(v) for v in speed),
                    gust=self.number(table, "gust", "wind.", default=0.0, low=0.0, high=top),
                    gust_time=self.number(table, "gust_time", "wind.", default=Wind.gust_time, low=0.0,
                                          high=1e4, strict=True), max=top)


    def faults(self, raw: dict, n: int, duration: float) -> Faults:
        """The [faults] table: `dropout` [{ agent, at }], `comm_loss`, `stale_after`, `stale_margin`."""
        table = self.table(raw, "faults", "", ("dropout", "comm_loss", "stale_after", "stale_margin", "reassign"))
        entries = table.get("dropout", [])
        if not isinstance(entries, list):
            raise self.fail("faults.dropout", f"expected a list of {{ agent, at }} tables, got {_show(entries)}")
        dropouts = []
        for index, entry in enumerate(entries):
            where = f"faults.dropout[{index}]."
            if not isinstance(entry, dict):
                raise self.fail(where[:-1], f"expected a table {{ agent, at }}, got {_show(entry)}")
            self.keys(entry, ("agent", "at"), where)
            dropouts.append(Dropout(agent=self.integer(entry, "agent", where, high=n - 1),
                                    at=self.number(entry, "at", where, low=0.0, high=duration)))
        if len({d.agent for d in dropouts}) != len(dropouts):
            raise self.fail("faults.dropout", "expected each agent at most once")
        reassign = table.get("reassign", False)
        if not isinstance(reassign, bool):
            raise self.fail("faults.reassign", f"expected true or false, got {_show(reassign)}")
        return Faults(dropouts=tuple(dropouts), reassign=reassign,
                      comm_loss=self.number(table, "comm_loss", "faults.", default=0.0, low=0.0, high=1.0),
                      stale_after=self.integer(table, "stale_after", "faults.", default=Faults.stale_after),
                      stale_margin=self.number(table, "stale_margin", "faults.", default=Faults.stale_margin,
                                               low=0.0, high=10.0))

@dataclass(frozen=True)
class _PatternContext:
    n: int
    rng: np.random.Generator
    center: np.ndarray
    ws_min: np.ndarray
    ws_max: np.ndarray
    d_safe: float


class _Consistency:
    """Checks across sections, after every value is well-typed."""

    def __init__(self, reader: _Reader, scenario: Scenario, model: Model):
        self.fail, self.s, self.model = reader.fail, scenario, model

    def check(self) -> None:
        s = self.s
        self.inside(s.starts, "agents.start", "start")
        self.separated(s.starts, "agents.start")
        for index, frame in enumerate(s.show):
            key = f"show[{index}].formation"
            self.inside(frame.slots, key, "slot", spin_center=frame.center if frame.spin else None)
            self.spin_reachable(frame, key)
            if self.model.planar:
                self.same_altitude(frame.slots, key)
        for index, obstacle in enumerate(s.obstacles):
            self.starts_clear_of(obstacle, f"obstacles[{index}]")

    def inside(self, points: np.ndarray, key: str, what: str, spin_center: np.ndarray | None = None) -> None:
        lo, hi = self.s.workspace_min, self.s.workspace_max
        pts = points
        if spin_center is not None:  # a spinning formation sweeps the disc of its largest radius
            radius = np.linalg.norm(points[:, :2] - spin_center[:2], axis=1)
            worst = int(np.argmax(radius))
            pts = np.vstack([points, spin_center + radius[worst] * np.array(
                [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]) + [0, 0, points[worst, 2] - spin_center[2]]])
        bad = np.flatnonzero(np.any((pts < lo) | (pts > hi), axis=1))
        if len(bad):
            p = pts[bad[0]]
            label = f"{what} {bad[0]}" if bad[0] < len(points) else "the disc swept by the spinning formation"
            raise self.fail(key, f"{label} at ({p[0]:g}, {p[1]:g}, {p[2]:g}) lies outside the workspace "
                            f"[{lo.tolist()}, {hi.tolist()}]; expected every {what} inside it")

    def separated(self, points: np.ndarray, key: str) -> None:
        if len(points) < 2:
            return
        scaled = points / np.array([1.0, 1.0, self.s.downwash])
        dist, idx = cKDTree(scaled).query(scaled, k=2)
        i = int(np.argmin(dist[:, 1]))
        if dist[i, 1] < self.s.d_safe:
            raise self.fail(key, f"starts of drones {i} and {int(idx[i, 1])} are {dist[i, 1]:.3g} m apart "
                            f"(ellipsoidal), closer than safety.d_safe {self.s.d_safe:g} m")

    def spin_reachable(self, frame: Keyframe, key: str) -> None:
        radius = float(np.max(np.linalg.norm(frame.slots[:, :2] - frame.center[:2], axis=1)))
        speed = abs(frame.spin) * radius
        if speed > 0.8 * self.model.v_max:
            raise self.fail(f"{key}.spin", f"the outermost slot would move at {speed:.3g} m/s; expected at most "
                            f"80% of the speed limit {self.model.v_max:g} m/s (lower spin or radius)")

    def same_altitude(self, slots: np.ndarray, key: str) -> None:
        altitudes = np.unique(np.round(self.s.starts[:, 2], 9))
        bad = ~np.isin(np.round(slots[:, 2], 9), altitudes)
        if bad.any():
            raise self.fail(key, f"slot at altitude {slots[np.argmax(bad), 2]:g} m; the {self.model.name} flies "
                            f"at fixed altitude, expected the start altitude(s) {altitudes.tolist()}")
        if len(altitudes) > 1:
            raise self.fail("agents.start", f"the {self.model.name} needs all drones at one altitude, got "
                            f"{altitudes.tolist()}")

    def starts_clear_of(self, obstacle: Obstacle, key: str) -> None:
        rel = self.s.starts - obstacle.at(0.0)[0]
        if obstacle.shape == "cylinder":
            rel[:, 2] = 0.0
        inside = np.linalg.norm(rel, axis=1) < obstacle.radius
        if inside.any():
            raise self.fail(key, f"drone {int(np.argmax(inside))} starts inside the obstacle; expected all starts "
                            "outside every obstacle")


def jittered(starts: np.ndarray, radius: float, rng: np.random.Generator, planar: bool, d_safe: float,
             downwash: float, ws_min: np.ndarray, ws_max: np.ndarray) -> np.ndarray:
    """(N, 3) `starts` each moved by a random offset, uniform in a ball (a horizontal disc when `planar`) of
    `radius` m, at most half the smallest gap above d_safe (ellipsoidal), so the starts stay d_safe apart;
    kept in the workspace."""
    n = len(starts)
    scaled = starts / np.array([1.0, 1.0, downwash])
    gap = cKDTree(scaled).query(scaled, k=2)[0][:, 1].min() if n > 1 else np.inf
    radius = min(radius, max(0.0, (gap - d_safe) / 2) * min(1.0, downwash))
    direction = rng.normal(size=(n, 3)) * ([1.0, 1.0, 0.0] if planar else 1.0)
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    length = radius * rng.uniform(size=(n, 1)) ** (1 / (2 if planar else 3))
    return np.clip(starts + direction * length, ws_min, ws_max)


def _formation_center(spec: dict, default: np.ndarray) -> np.ndarray:
    """The rotation centre of a formation: its `center` ([x, y] or [x, y, z]) and `altitude` keys."""
    center = np.array(default, float)
    given = spec.get("center")
    if isinstance(given, list) and len(given) in (2, 3):
        center[: len(given)] = given
    if isinstance(spec.get("altitude"), (int, float)):
        center[2] = spec["altitude"]
    return center


def _show(value: Any) -> str:
    """A short rendering of a bad value for messages."""
    text = repr(value)
    kind = type(value).__name__
    return f"{kind} {text[:40]}{'...' if len(text) > 40 else ''}"
