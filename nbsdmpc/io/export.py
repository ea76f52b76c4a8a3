"""`nbsdmpc export`: a checked run directory as files that show tools fly (DESIGN section 4.1).

- `csv`: one file per drone, `t,x,y,z,vx,vy,vz` at the run's samples (10 significant digits);
- `skybrush-csv`: a ZIP of one CSV per drone, `Time_msec,x_m,y_m,z_m,Red,Green,Blue`, the format
  Skybrush Studio imports (positions rounded to 1 mm, times to 1 ms);
- `crazyswarm`: one CSV per drone of 7th-order polynomial pieces, `Duration,x^0,...,x^7,y^0,...,z^7,
  yaw^0,...,yaw^7` in ascending powers of the piece's local time (Crazyswarm's uploadTrajectory
  format), fitted by least squares to the model's exact motion with position, velocity and
  acceleration continuous at the joints; the fewest equal pieces that meet the tolerance.

Positions may be scaled (one factor) and offset into a flight area (for crazyswarm into the area shrunk
by the fit tolerance, so the fitted motion stays inside it). The run is re-checked by the continuous-time
checker; a show whose minimum distance, after scaling, is below d_safe is refused (InputError, exit 2)
unless forced. A crazyswarm show of more pieces per drone than the firmware holds (FIRMWARE_PIECES) is
refused too, unless `split`: then it is written as consecutive uploads `part_00/`, `part_01/`, ... of at
most that many pieces, each to be started at its start time. Every export writes `manifest.json` (beside
the ZIP for skybrush-csv: `<name>.manifest.json`) with the placement, the checked distance, the fit and
the parts. Every output appears atomically.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial import cKDTree

from nbsdmpc.check import safety
from nbsdmpc.errors import InputError, did_you_mean
from nbsdmpc.io import rundir
from nbsdmpc.io.files import atomic_dir, atomic_open
from nbsdmpc.io.trajectory import Trajectory, read_csv

FORMATS: tuple[str, ...] = ("csv", "skybrush-csv", "crazyswarm")
DEFAULT_OUT = {"csv": "export/csv", "skybrush-csv": "export/skybrush.zip", "crazyswarm": "export/crazyswarm"}
CSV_COLUMNS = ("t", "x", "y", "z", "vx", "vy", "vz")
SKYBRUSH_COLUMNS = ("Time_msec", "x_m", "y_m", "z_m", "Red", "Green", "Blue")
POLY_ORDER = 7
POLY_AXES = ("x", "y", "z", "yaw")
CRAZYSWARM_COLUMNS = ("Duration",) + tuple(f"{a}^{k}" for a in POLY_AXES for k in range(POLY_ORDER + 1))
FIRMWARE_PIECES = 31  # the Crazyflie firmware's trajectory memory holds at most 31 poly4d pieces
FIT_POINTS_PER_STEP = 4  # the fit sees the exact motion at this many times per control interval
ERROR_POINTS_PER_STEP = 10  # ... and its error is measured at these (more, and different) times
DEFAULT_TOLERANCE = 0.05  # m, the crazyswarm fit's default maximum position error
WHITE = (255, 255, 255)
# Skybrush Studio's safety-check defaults (its export code's fallbacks): what the tool flags in an imported show
SKYBRUSH_LIMITS = {"min_distance": 3.0, "max_velocity_xy": 8.0, "max_velocity_z": 2.0, "max_acceleration": 4.0,
                   "max_altitude": 150.0}
REGULARIZATION = 1e-10  # on the normalized coefficients: keeps the KKT matrix regular


@dataclass(frozen=True)
class Placement:
    """p_export = scale * p_run + offset: one scale factor, so shapes and distance ratios are kept."""

    scale: float = 1.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def apply(self, positions: np.ndarray) -> np.ndarray:
        return np.asarray(positions) * self.scale + np.asarray(self.offset)


@dataclass(frozen=True)
class PolyFit:
    """Equal-duration 7th-order pieces for every drone: coeffs[i, piece, axis, power] (axes x, y, z)."""

    duration: float  # of every piece (s)
    coeffs: np.ndarray  # (N, M, 3, 8), ascending powers of local time tau in [0, duration]
    max_error_m: float  # largest position distance to the exact motion, at ERROR_POINTS_PER_STEP per step
    worst_agent: int

    @property
    def pieces(self) -> int:
        return int(self.coeffs.shape[1])


@dataclass(frozen=True)
class ExportResult:
    """What was written and how faithful and safe it is."""

    path: Path
    fmt: str
    files: int
    placement: Placement
    min_separation_m: float  # checked (continuous time, ellipsoidal), after scaling
    d_safe: float
    max_error_m: float  # exported positions against the run's (csv, skybrush: rounding; crazyswarm: fit)
    max_speed_m_s: float  # after scaling
    pieces: int | None  # crazyswarm only
    warnings: tuple[str, ...]
    parts: tuple[float, ...] = ()  # crazyswarm with split: start time (s) of every upload, in order
    limits: dict | None = None  # skybrush-csv: the show-tool limits checked
    manifest: Path | None = None


# ---------------------------------------------------------------- entry point


def export(run_dir: str | Path, fmt: str, out: str | Path | None = None, *,
           area: tuple[float, ...] | None = None, d_safe: float | None = None, force: bool = False,
           tolerance: float | None = None, color: tuple[int, int, int] = WHITE,
           split: bool = False, limits: dict[str, float] | None = None) -> ExportResult:
    """Check the run, place it in the flight area, refuse it if unsafe, then write `fmt` to `out`. The
    crazyswarm fit `tolerance` (m in the flight area) defaults to DEFAULT_TOLERANCE scaled with the show
    when `area` shrinks it, so the fit distorts the formations by the same fraction at every size."""
    if fmt not in FORMATS:
        raise InputError(f'--format: unknown format "{fmt}"{did_you_mean(str(fmt), FORMATS)}; '
                         f"expected one of {', '.join(FORMATS)}")
    run_dir = Path(run_dir)
    if not (run_dir / "run.json").is_file() or not (run_dir / "trajectory.csv").is_file():
        raise InputError(f"{run_dir}: not a run directory; expected run.json and trajectory.csv in it")
    if tolerance is not None and not (math.isfinite(tolerance) and tolerance > 0):
        raise InputError(f"--tolerance: expected a positive number of metres, got {tolerance:g}")
    spec, _ = safety.read_run_spec(run_dir / "run.json")
    report = safety.check_run(run_dir)
    traj = read_csv(run_dir / "trajectory.csv")
    if tolerance is None:
        shrink = fit_area(traj.positions, area).scale if area is not None else 1.0
        tolerance = DEFAULT_TOLERANCE * min(1.0, shrink)
    margin = tolerance if fmt == "crazyswarm" else 0.0  # the fit strays from the motion by up to this
    placement = fit_area(traj.positions, area, margin) if area is not None else Placement()
    required = spec.d_safe if d_safe is None else d_safe
    min_sep = report.min_separation_m * placement.scale
    warnings = _safety_gate(run_dir, report, min_sep, required, placement.scale, force)
    if json.loads((run_dir / "run.json").read_text()).get("complete") is False:
        warnings.append(f"{run_dir} holds an interrupted run (complete: false); the show ends early")
    out = Path(out) if out is not None else run_dir / DEFAULT_OUT[fmt]
    if fmt == "skybrush-csv" and out.is_dir():
        raise InputError(f"--out: {out} is a directory; expected a .zip file name for skybrush-csv")
    if fmt != "skybrush-csv" and out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory; expected a directory for {fmt}")
    out.parent.mkdir(parents=True, exist_ok=True)
    positions = placement.apply(traj.positions)
    velocities = traj.velocities * placement.scale
    speed = float(np.max(np.linalg.norm(velocities, axis=2)))
    pieces, parts = None, ()
    if fmt == "csv":
        error = write_csv_dir(out, traj.t, positions, velocities)
    elif fmt == "skybrush-csv":
        broken = limit_violations(traj.t, positions, velocities, {**SKYBRUSH_LIMITS, **(limits or {})})
        if broken and not force:
            raise InputError(f"{run_dir}: skybrush-csv: Skybrush Studio's safety check would flag this show: "
                             f"{broken[0]}" + (f" (and {len(broken) - 1} more limit(s))" if len(broken) > 1 else "")
                             + "; set the limits of the drones that fly it with --limits KEY=VALUE,... or --force")
        warnings += [f"skybrush-csv: {b}; exported because of --force" for b in broken]
        error = write_skybrush_zip(out, traj.t, positions, color)
        if np.any(np.abs(traj.t * 1000 - np.round(traj.t * 1000)) > 1e-6):
            warnings.append("skybrush-csv: sample times are not whole milliseconds; rounded to 1 ms")
    else:
        fit = fit_run(traj, spec, placement, tolerance)
        if fit.pieces > FIRMWARE_PIECES and not split:
            raise InputError(f"{run_dir}: crazyswarm: every drone ({drone_name(0, traj.n_agents)} to "
                             f"{drone_name(traj.n_agents - 1, traj.n_agents)}) needs {fit.pieces} pieces to stay within "
                             f"{tolerance:g} m, more than the {FIRMWARE_PIECES} the Crazyflie firmware holds (4096 bytes, "
                             f"132 per piece); raise --tolerance, or --split to write uploads of at most "
                             f"{FIRMWARE_PIECES} pieces with their start times")
        parts = write_crazyswarm_dir(out, fit, FIRMWARE_PIECES if split else fit.pieces)
        error, pieces = fit.max_error_m, fit.pieces
        if fit.max_error_m > tolerance:
            warnings.append(f"crazyswarm: fitting error {fit.max_error_m:.3g} m exceeds the tolerance "
                            f"{tolerance:g} m even with {fit.pieces} pieces (one per two control steps)")
    result = ExportResult(path=out, fmt=fmt, files=traj.n_agents, placement=placement, min_separation_m=min_sep,
                          d_safe=required, max_error_m=float(error), max_speed_m_s=speed, pieces=pieces,
                          warnings=tuple(warnings), parts=parts if split else (),
                          limits={**SKYBRUSH_LIMITS, **(limits or {})} if fmt == "skybrush-csv" else None)
    return write_manifest(result, run_dir, float(traj.t[-1]), tolerance if fmt == "crazyswarm" else None)


def write_manifest(result: ExportResult, run_dir: Path, duration: float, tolerance: float | None) -> ExportResult:
    """manifest.json of an export (module docstring): what a show operator needs beside the files."""
    path = (result.path.with_name(result.path.stem + ".manifest.json") if result.fmt == "skybrush-csv"
            else result.path / "manifest.json")
    manifest = {
        "format": result.fmt, "run_dir": str(run_dir), "drones": result.files, "duration_s": duration,
        "placement": {"scale": result.placement.scale, "offset_m": list(result.placement.offset),
                      "rule": "p_export = scale * p_run + offset"},
        "checked_min_distance_m": result.min_separation_m, "d_safe_m": result.d_safe,
        "max_position_error_m": result.max_error_m, "fit_tolerance_m": tolerance, "max_speed_m_s": result.max_speed_m_s,
        "pieces_per_drone": result.pieces, "limits": result.limits,
        "parts": [{"dir": f"part_{j:02d}", "start_s": start} for j, start in enumerate(result.parts)],
        "warnings": list(result.warnings),
    }
    rundir.write_json(path, manifest)
    return replace(result, manifest=path)


def _safety_gate(run_dir: Path, report: safety.SafetyReport, min_sep: float, required: float,
                 scale: float, force: bool) -> list[str]:
    """Refuse (InputError) a show closer than d_safe unless forced; other violations become warnings."""
    warnings = []
    scaled = f" after scaling by {scale:.4g}" if scale != 1.0 else ""
    if min_sep < required:
        message = (f"{run_dir}: the checked minimum distance is {min_sep:.4g} m{scaled}, below d_safe "
                   f"{required:g} m")
        if not force:
            raise InputError(f"{message}; refusing to export (use --force to export anyway, or --d-safe for "
                             f"the drones that will fly it)")
        warnings.append(f"{message}; exported because of --force")
    others = [v for v in report.violations if v.kind != "collision"]
    if others:
        warnings.append(f"the checker found {len(others)} other violation(s), worst: {others[0].describe()}")
    return warnings


def limit_violations(t: np.ndarray, positions: np.ndarray, velocities: np.ndarray, limits: dict[str, float]) -> list[str]:
    """The show's worst breach of each limit (min_distance between drones, max_velocity_xy, max_velocity_z
    up or down, max_acceleration, max_altitude), at the samples, naming the drones and the time."""
    unknown = [k for k in limits if k not in SKYBRUSH_LIMITS]
    if unknown:
        raise InputError(f'--limits: unknown limit "{unknown[0]}"{did_you_mean(unknown[0], SKYBRUSH_LIMITS)}; '
                         f"expected some of {', '.join(SKYBRUSH_LIMITS)}")
    n, out = positions.shape[1], []
    closest = (np.inf, 0, 0, 0)  # distance, sample, drone, its nearest drone
    for k, p in enumerate(positions if n > 1 else ()):
        gap, near = cKDTree(p).query(p, k=2)
        i = int(np.argmin(gap[:, 1]))
        closest = min(closest, (float(gap[i, 1]), k, i, int(near[i, 1])))
    if closest[0] < limits["min_distance"]:
        gap, k, i, j = closest
        out.append(f"min_distance: {drone_name(min(i, j), n)} and {drone_name(max(i, j), n)} are {gap:.3g} m apart at t = {t[k]:g} s "
                   f"(limit {limits['min_distance']:g} m)")
    accel = np.linalg.norm(np.diff(velocities, axis=0), axis=2) / np.diff(t)[:, None] if len(t) > 1 else np.zeros((0, n))
    for key, values, times, unit in (
            ("max_velocity_xy", np.linalg.norm(velocities[..., :2], axis=2), t, "m/s"),
            ("max_velocity_z", np.abs(velocities[..., 2]), t, "m/s"),
            ("max_acceleration", accel, t[:-1], "m/s^2"),
            ("max_altitude", positions[..., 2], t, "m")):
        if values.size and values.max() > limits[key]:
            k, i = np.unravel_index(int(np.argmax(values)), values.shape)
            out.append(f"{key}: {drone_name(int(i), n)} reaches {values[k, i]:.3g} {unit} at t = {times[k]:g} s "
                       f"(limit {limits[key]:g} {unit})")
    return out


def fit_area(positions: np.ndarray, area: tuple[float, ...], margin: float = 0.0) -> Placement:
    """The largest uniform scale and the offset that put the show's bounding box centred in `area`, kept
    `margin` m inside every face."""
    if len(area) != 6 or not all(math.isfinite(a) for a in area):
        raise InputError(f"--area: expected xmin,ymin,zmin,xmax,ymax,zmax (6 finite numbers), got {list(area)}")
    lo_a, hi_a = np.array(area[:3], float), np.array(area[3:], float)
    if np.any(hi_a <= lo_a):
        raise InputError(f"--area: max {hi_a.tolist()} must exceed min {lo_a.tolist()} on every axis")
    if np.any(hi_a - lo_a <= 2 * margin):
        raise InputError(f"--area: {list(area)} is no wider than twice the fit tolerance {margin:g} m on some axis")
    lo_a, hi_a = lo_a + margin, hi_a - margin
    pts = np.asarray(positions).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = hi - lo
    ratios = [(hi_a[k] - lo_a[k]) / extent[k] for k in range(3) if extent[k] > 1e-9]
    scale = min(ratios) if ratios else 1.0
    offset = (lo_a + hi_a) / 2 - scale * (lo + hi) / 2
    return Placement(scale=float(scale), offset=tuple(float(o) for o in offset))


# ---------------------------------------------------------------- csv and skybrush-csv


def drone_name(i: int, n: int) -> str:
    """File stem of drone i, zero-padded so files sort in drone order."""
    return f"drone_{i:0{max(3, len(str(n - 1)))}d}"


def write_csv_dir(out: Path, t: np.ndarray, positions: np.ndarray, velocities: np.ndarray) -> float:
    """One `t,x,y,z,vx,vy,vz` file per drone; returns the bound on the position rounding error (m)."""
    n = positions.shape[1]
    with atomic_dir(out) as tmp:
        for i in range(n):
            table = np.column_stack([t, positions[:, i], velocities[:, i]])
            np.savetxt(tmp / f"{drone_name(i, n)}.csv", table, fmt="%.10g", delimiter=",",
                       header=",".join(CSV_COLUMNS), comments="")
            (tmp / f"{drone_name(i, n)}.csv").chmod(0o644)
    return float(5e-10 * math.sqrt(3) * np.abs(positions).max())  # the bound of 10 significant digits


def write_skybrush_zip(out: Path, t: np.ndarray, positions: np.ndarray, color: tuple[int, int, int]) -> float:
    """A ZIP of one Skybrush CSV per drone (ms, m to 1 mm, RGB 0-255); returns the rounding error (m)."""
    n = positions.shape[1]
    msec = np.round(np.asarray(t) * 1000).astype(np.int64)
    rounded = np.round(positions, 3)
    with atomic_open(out, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as archive:
        for i in range(n):
            buf = io.StringIO()
            buf.write(",".join(SKYBRUSH_COLUMNS) + "\n")
            for ms, (x, y, z) in zip(msec, rounded[:, i]):
                buf.write(f"{ms},{x:.3f},{y:.3f},{z:.3f},{color[0]},{color[1]},{color[2]}\n")
            archive.writestr(f"{drone_name(i, n)}.csv", buf.getvalue())
    return float(np.max(np.linalg.norm(rounded - positions, axis=2)))


# ---------------------------------------------------------------- crazyswarm: 7th-order pieces


def fit_run(traj: Trajectory, spec: safety.CheckSpec, placement: Placement, tolerance: float) -> PolyFit:
    """The fewest equal pieces (doubling, then bisection) whose fit stays within `tolerance` of the motion."""
    t_fit, p_fit = exact_motion(traj, spec, placement, FIT_POINTS_PER_STEP)
    t_err, p_err = exact_motion(traj, spec, placement, ERROR_POINTS_PER_STEP)
    v0, v1 = traj.velocities[0] * placement.scale, traj.velocities[-1] * placement.scale
    max_pieces = max(1, traj.n_steps // 2)  # >= 2 control steps (8 fitted times) per piece of 8 coefficients

    def attempt(m: int) -> PolyFit:
        return fit_pieces(t_fit, p_fit, v0, v1, float(traj.t[-1]), m, t_err, p_err)

    low, m = 0, 1  # low: the largest count known to fail
    best = attempt(m)
    while best.max_error_m > tolerance and m < max_pieces:
        low, m = m, min(2 * m, max_pieces)
        best = attempt(m)
    while best.max_error_m <= tolerance and m - low > 1:  # bisect down to the fewest pieces that pass
        mid = (low + m) // 2
        trial = attempt(mid)
        if trial.max_error_m <= tolerance:
            m, best = mid, trial
        else:
            low = mid
    return best


def exact_motion(traj: Trajectory, spec: safety.CheckSpec, placement: Placement,
                 per_step: int) -> tuple[np.ndarray, np.ndarray]:
    """Times and placed positions (S, N, 3) of the model's exact motion, per_step per interval plus the end."""
    s = np.arange(per_step) * spec.dt / per_step
    times = [traj.t[k] + s for k in range(traj.n_steps)] + [traj.t[-1:]]
    pos = [safety.interval_positions(traj, spec.model, spec.dt, k, s) for k in range(traj.n_steps)]
    return np.concatenate(times), placement.apply(np.concatenate(pos + [traj.positions[-1:]]))


def _derivative_rows(order: int, s: np.ndarray) -> np.ndarray:
    """(len(s), 8): d^order/ds^order of [1, s, ..., s^7] at each s."""
    k = np.arange(POLY_ORDER + 1)
    factor = np.array([math.factorial(j) / math.factorial(j - order) if j >= order else 0.0 for j in k])
    return factor * np.asarray(s, float)[:, None] ** np.maximum(k - order, 0)


def _derivative_row(order: int, s: float) -> np.ndarray:
    """d^order/ds^order of [1, s, ..., s^7] at s."""
    return _derivative_rows(order, np.array([s]))[0]


def _basis(times: np.ndarray, duration: float, m: int) -> scipy.sparse.csr_matrix:
    """(len(times), 8m) sparse design matrix: each time's piece and normalized local time s = tau / duration."""
    piece = np.minimum((times / duration).astype(int), m - 1)
    s = times / duration - piece
    powers = s[:, None] ** np.arange(POLY_ORDER + 1)
    rows = np.repeat(np.arange(len(times)), POLY_ORDER + 1)
    cols = (8 * piece[:, None] + np.arange(POLY_ORDER + 1)).ravel()
    return scipy.sparse.csr_matrix((powers.ravel(), (rows, cols)), shape=(len(times), 8 * m))


def _constraints(m: int) -> np.ndarray:
    """Rows: value, 1st and 2nd derivative equal at every joint; then p(0), p'(0), p(end), p'(end)."""
    rows = []
    for j in range(m - 1):
        for order in range(3):
            row = np.zeros(8 * m)
            row[8 * j: 8 * j + 8] = _derivative_row(order, 1.0)
            row[8 * (j + 1): 8 * (j + 1) + 8] = -_derivative_row(order, 0.0)
            rows.append(row)
    for piece, s in ((0, 0.0), (m - 1, 1.0)):
        for order in range(2):
            row = np.zeros(8 * m)
            row[8 * piece: 8 * piece + 8] = _derivative_row(order, s)
            rows.append(row)
    return np.array(rows)


def fit_pieces(t_fit: np.ndarray, p_fit: np.ndarray, v_start: np.ndarray, v_end: np.ndarray, t_end: float,
               m: int, t_err: np.ndarray, p_err: np.ndarray) -> PolyFit:
    """Least-squares fit of m equal pieces to p_fit (S, N, 3), C2 at joints, start/end position and velocity
    matched exactly; all drones and axes at once (they share the design matrix)."""
    duration = t_end / m
    n = p_fit.shape[1]
    a, c = _basis(t_fit, duration, m), _constraints(m)
    nbound = 2  # per end: position, velocity
    rhs = np.zeros((len(c), n * 3))
    rhs[-2 * nbound:] = np.vstack([p_fit[0].ravel(), (v_start * duration).ravel(),
                                   p_fit[-1].ravel(), (v_end * duration).ravel()])
    # KKT system of min ||A x - b||^2 s.t. C x = d; sparse (A^T A is block diagonal), so long shows stay fast
    gram = (a.T @ a).tocsc() + REGULARIZATION * scipy.sparse.identity(a.shape[1], format="csc")
    cs = scipy.sparse.csc_matrix(c)
    kkt = scipy.sparse.bmat([[gram, cs.T], [cs, None]], format="csc")
    lu = scipy.sparse.linalg.splu(kkt, permc_spec="MMD_AT_PLUS_A")  # symmetric ordering: fast multi-rhs solves
    right = np.vstack([a.T @ p_fit.reshape(len(t_fit), n * 3), rhs])
    solution = lu.solve(right)
    solution += lu.solve(right - kkt @ solution)  # one step of iterative refinement
    normalized = solution[: a.shape[1]].reshape(m, POLY_ORDER + 1, n, 3)  # powers of s = tau / duration
    coeffs = normalized.transpose(2, 0, 3, 1) / duration ** np.arange(POLY_ORDER + 1)  # powers of tau
    error = np.linalg.norm(evaluate(coeffs, duration, t_err) - p_err, axis=2)  # (S, N)
    worst = np.unravel_index(int(np.argmax(error)), error.shape)
    return PolyFit(duration=duration, coeffs=coeffs, max_error_m=float(error.max()), worst_agent=int(worst[1]))


def evaluate(coeffs: np.ndarray, duration: float, times: np.ndarray, order: int = 0) -> np.ndarray:
    """(len(times), N, 3) position (order 0) or its order-th time derivative of PolyFit.coeffs."""
    m = coeffs.shape[1]
    piece = np.minimum((np.asarray(times) / duration).astype(int), m - 1)
    tau = np.asarray(times) - piece * duration
    rows = _derivative_rows(order, tau)  # (S, 8): d^order/dtau^order of tau^k
    return np.einsum("sk,nsak->sna", rows, coeffs[:, piece])


def write_crazyswarm_dir(out: Path, fit: PolyFit, per_part: int) -> tuple[float, ...]:
    """One Crazyswarm CSV per drone: Duration then x, y, z, yaw coefficients (yaw held at 0); in
    directories part_00, part_01, ... of `per_part` pieces each when the fit has more. The parts' start times."""
    n, m = fit.coeffs.shape[:2]
    starts = tuple(float(j * fit.duration) for j in range(0, m, per_part))
    with atomic_dir(out) as tmp:
        for part, first in enumerate(range(0, m, per_part)):
            folder = tmp if len(starts) == 1 else tmp / f"part_{part:02d}"
            folder.mkdir(exist_ok=True)
            folder.chmod(0o755)
            rows = range(first, min(first + per_part, m))
            for i in range(n):
                table = np.zeros((len(rows), len(CRAZYSWARM_COLUMNS)))
                table[:, 0] = fit.duration
                table[:, 1: 1 + 3 * (POLY_ORDER + 1)] = fit.coeffs[i, rows].reshape(len(rows), -1)
                path = folder / f"{drone_name(i, n)}.csv"
                np.savetxt(path, table, fmt="%.12g", delimiter=",", header=",".join(CRAZYSWARM_COLUMNS), comments="")
                path.chmod(0o644)
    return starts
