"""The run directory's trajectory.csv: one row per agent per step, read and written as a contract.

Header `t,agent,x,y,z,vx,vy,vz` then model-specific columns (unicycle: heading,speed,turn_rate;
double_integrator: ax,ay,az, the input applied on [t, t+dt); the final row repeats the last input).
Rows are sorted by step then agent, agents are 0..N-1, every agent has a row at every step, t starts at 0
with equal steps. `read_csv` checks all of that and raises InputError naming the file and the column.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from nbsdmpc.io.files import atomic_open

import numpy as np

from nbsdmpc.errors import InputError

BASE_COLUMNS: tuple[str, ...] = ("t", "agent", "x", "y", "z", "vx", "vy", "vz")
EXPECTED_HEADER = ",".join(BASE_COLUMNS)
_T_REL_TOL = 1e-6  # times are written with 10 significant digits
_WRITE_CHUNK = 10_000  # rows formatted per string operation


@dataclass(frozen=True)
class Trajectory:
    """Sampled states of N agents at K+1 equally spaced times (positions in m, velocities in m/s)."""

    t: np.ndarray  # (K+1,)
    positions: np.ndarray  # (K+1, N, 3)
    velocities: np.ndarray  # (K+1, N, 3)
    extra: np.ndarray  # (K+1, N, E) model-specific columns
    extra_columns: tuple[str, ...]

    def __post_init__(self) -> None:
        """Check that the arrays agree in shape, so every consumer can index them blindly."""
        k1 = len(self.t)
        if np.ndim(self.t) != 1 or k1 == 0:
            raise ValueError(f"Trajectory.t must be a non-empty 1-D array, got shape {np.shape(self.t)}")
        shape = np.shape(self.positions)
        if len(shape) != 3 or shape[0] != k1 or shape[2] != 3 or shape[1] == 0:
            raise ValueError(f"Trajectory.positions must be ({k1}, N, 3), got {shape}")
        if np.shape(self.velocities) != shape:
            raise ValueError(f"Trajectory.velocities must be {shape}, got {np.shape(self.velocities)}")
        want_extra = (k1, shape[1], len(self.extra_columns))
        if np.shape(self.extra) != want_extra:
            raise ValueError(f"Trajectory.extra must be {want_extra}, got {np.shape(self.extra)}")

    @property
    def n_agents(self) -> int:
        """N, the number of agents."""
        return int(self.positions.shape[1])

    @property
    def n_steps(self) -> int:
        """K, the number of intervals (there are K+1 samples)."""
        return int(len(self.t) - 1)

    def column(self, name: str) -> np.ndarray:
        """(K+1, N) values of one model-specific column, so callers need not know its index."""
        if name not in self.extra_columns:
            raise KeyError(f'trajectory has no column "{name}" (columns: {", ".join(self.extra_columns)})')
        return self.extra[:, :, self.extra_columns.index(name)]


def to_rows(traj: Trajectory) -> np.ndarray:
    """(rows, 8+E) table in file order (step-major, then agent), the one layout write and read share."""
    k1, n = len(traj.t), traj.n_agents
    t = np.repeat(np.asarray(traj.t, dtype=float), n)[:, None]
    agent = np.tile(np.arange(n, dtype=float), k1)[:, None]
    flat = [np.asarray(a, dtype=float).reshape(k1 * n, -1) for a in (traj.positions, traj.velocities, traj.extra)]
    return np.hstack([t, agent, *flat])


def write_csv(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write trajectory.csv atomically (temp file in the same directory, then os.replace), '%.10g' numbers."""
    path = Path(path)
    columns = BASE_COLUMNS + tuple(traj.extra_columns)
    row_fmt = ",".join(["%.10g", "%d"] + ["%.10g"] * (len(columns) - 2)) + "\n"
    rows = to_rows(traj)
    with atomic_open(path) as fh:
        fh.write(",".join(columns) + "\n")
        for start in range(0, len(rows), _WRITE_CHUNK):  # one %-format per chunk: C speed, bounded memory
            chunk = rows[start : start + _WRITE_CHUNK]
            fh.write((row_fmt * len(chunk)) % tuple(chunk.ravel().tolist()))


def as_written(traj: Trajectory) -> Trajectory:
    """`traj` as trajectory.csv holds it, every number through write_csv's '%.10g': what `nbsdmpc check`
    reads back, so a check of this in memory finds exactly what the check of the file finds."""
    rows = to_rows(traj)
    grid = np.array(("%.10g " * rows.size % tuple(rows.ravel().tolist())).split(), float).reshape(
        len(traj.t), traj.n_agents, rows.shape[1])
    return Trajectory(t=grid[:, 0, 0].copy(), positions=grid[:, :, 2:5].copy(), velocities=grid[:, :, 5:8].copy(),
                      extra=grid[:, :, 8:].copy(), extra_columns=tuple(traj.extra_columns))


def read_csv(path: str | os.PathLike) -> Trajectory:
    """Read and validate trajectory.csv; any deviation from the contract raises InputError naming the file."""
    path = Path(path)
    columns = _read_header(path)
    data = _load_numbers(path, columns)
    _check_finite(path, columns, data)
    n = _check_agents(path, data[:, 1])
    k1 = len(data) // n
    t = _check_times(path, data[:, 0].reshape(k1, n))
    grid = data.reshape(k1, n, len(columns))
    return Trajectory(
        t=t,
        positions=grid[:, :, 2:5].copy(),
        velocities=grid[:, :, 5:8].copy(),
        extra=grid[:, :, 8:].copy(),
        extra_columns=tuple(columns[8:]),
    )


def _read_header(path: Path) -> list[str]:
    """The header's column names, checked to start with t,agent,x,y,z,vx,vy,vz and to be unique."""
    try:
        with open(path, encoding="utf-8-sig") as fh:
            line = fh.readline()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc}); expected a trajectory CSV") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text; expected a CSV with header starting {EXPECTED_HEADER}") from None
    columns = [c.strip() for c in line.strip().split(",")] if line.strip() else []
    if not columns:
        raise InputError(f"{path}: empty file; expected header starting {EXPECTED_HEADER}")
    for i, name in enumerate(BASE_COLUMNS):
        if i < len(columns) and columns[i] == name:
            continue
        if name not in columns:
            raise InputError(f'{path}: column "{name}" missing; expected header starting {EXPECTED_HEADER}')
        raise InputError(f'{path}: column "{name}" out of place (column {i + 1} is "{columns[i]}"); '
                         f"expected header starting {EXPECTED_HEADER}")
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes or "" in columns:
        what = f'column "{dupes[0]}" repeated' if dupes else "empty column name"
        raise InputError(f"{path}: {what}; expected unique names after {EXPECTED_HEADER}")
    return columns


def _load_numbers(path: Path, columns: list[str]) -> np.ndarray:
    """All data rows as a (rows, cols) float array; a bad cell raises InputError with line and column."""
    try:
        with warnings.catch_warnings():  # an empty file is reported below, not warned about
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=float, comments=None,
                              encoding="utf-8-sig")
    except ValueError:
        _raise_bad_cell(path, columns)
        raise  # unreachable: _raise_bad_cell always raises
    if data.size == 0:
        raise InputError(f"{path}: no data rows; expected one row per agent per step after the header")
    if data.shape[1] != len(columns):
        raise InputError(f"{path}: rows have {data.shape[1]} values but the header names {len(columns)} columns; "
                         f"expected one value per column")
    return data


def _raise_bad_cell(path: Path, columns: list[str]) -> None:
    """Slow path after loadtxt failed: find the first row or cell that is not a number and say where."""
    with open(path, encoding="utf-8-sig") as fh:
        next(fh, None)
        for lineno, line in enumerate(fh, start=2):
            if not line.strip():
                continue
            cells = line.rstrip("\r\n").split(",")
            if len(cells) != len(columns):
                raise InputError(f"{path}: line {lineno} has {len(cells)} values; expected {len(columns)} "
                                 f"(one per column of the header)")
            for name, cell in zip(columns, cells):
                try:
                    float(cell)
                except ValueError:
                    raise InputError(f'{path}: line {lineno}, column "{name}": "{cell.strip()}" is not a number; '
                                     f"expected a number") from None
    raise InputError(f"{path}: cannot parse as CSV numbers; expected numeric rows after the header")


def _check_finite(path: Path, columns: list[str], data: np.ndarray) -> None:
    """Reject NaN and infinities, naming the first offending line and column."""
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(f'{path}: line {row + 2}, column "{columns[col]}": {data[row, col]} is not finite; '
                         f"expected a finite number")


def _check_agents(path: Path, agent: np.ndarray) -> int:
    """N from the agent column, checked to be 0..N-1 repeated for every step in order."""
    if np.any(agent != np.round(agent)) or agent.min() < 0:
        row = int(np.argmax((agent != np.round(agent)) | (agent < 0)))
        raise InputError(f'{path}: line {row + 2}, column "agent": {agent[row]:g}; expected an integer 0..N-1')
    n = int(agent.max()) + 1
    steps = -(-len(agent) // n)
    expected = np.tile(np.arange(n), steps)[: len(agent)]
    wrong = np.flatnonzero(agent != expected)
    if wrong.size:
        row = int(wrong[0])
        raise InputError(f'{path}: line {row + 2}, column "agent": {agent[row]:g} where agent {expected[row]} '
                         f"was expected; expected one row per agent 0..{n - 1} at every step, "
                         f"sorted by step then agent")
    if len(agent) % n:
        raise InputError(f'{path}: column "agent": the last step has {len(agent) % n} of {n} agents; '
                         f"expected one row per agent 0..{n - 1} at every step")
    return n


def _check_times(path: Path, t: np.ndarray) -> np.ndarray:
    """(K+1,) times from the (K+1, N) t column: equal within a step, starting at 0, equally spaced."""
    scale = max(1.0, float(np.abs(t).max()))
    spread = np.abs(t - t[:, :1]).max(axis=1)
    if np.any(spread > _T_REL_TOL * scale):
        step = int(np.argmax(spread > _T_REL_TOL * scale))
        raise InputError(f'{path}: column "t": step {step} has different times across agents; '
                         f"expected one time per step")
    times = t[:, 0].copy()
    if abs(times[0]) > _T_REL_TOL * scale:
        raise InputError(f'{path}: column "t": first time is {times[0]:g}; expected 0')
    if len(times) > 1:
        steps = np.diff(times)
        dt = steps[0]
        off = np.abs(steps - dt) > _T_REL_TOL * scale
        if dt <= 0 or off.any():
            step = int(np.argmax(off)) if off.any() else 0
            raise InputError(f'{path}: column "t": step {step + 1} is at {times[step + 1]:g} s; '
                             f"expected equal positive time steps of {dt:g} s")
    return times
