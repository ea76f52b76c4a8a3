"""Checkpoints of a closed-loop run, so a long flight survives a stop and resumes bit for bit.

A checkpoint pickles the whole loop: the step reached, the plant (its wind's random stream), the planner
with its solvers and warm starts (CasADi Functions pickle in CasADi's pickle context), and every step logged
so far. It is written between two steps, never at a stop (which may come mid-step, in the planner's
update), and atomically (a stop mid-write keeps the previous one). It is valid only for the code, scenario
and planner options it was made with: anything else is flown from the start, with a warning. Saving never
changes what the run computes (tests/test_checkpoint.py resumes each planner bit for bit). A checkpoint is a
pickle: loading one runs its code, so only a run's own files are meant to be resumed.
"""

from __future__ import annotations

import hashlib
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from importlib.util import find_spec
from pathlib import Path

from nbsdmpc.ocp.parallel import dumps, loads

FORMAT = 1


@dataclass(frozen=True)
class Checkpointing:
    """Where a run keeps its checkpoint and how often it writes one (seconds of wall time)."""

    path: Path
    every_s: float = 300.0


@lru_cache(maxsize=8)
def code_fingerprint(packages: tuple[str, ...] = ("nbsdmpc", "baselines")) -> str:
    """sha256 of the Python sources of `packages` (found, not imported) and of the numerical libraries'
    versions: a checkpoint resumes only under its own code."""
    from nbsdmpc.io.rundir import versions
    digest = hashlib.sha256()
    libraries = versions()
    digest.update(repr([(k, libraries[k]) for k in ("python", "numpy", "scipy", "casadi", "daqp")]).encode())
    for package in packages:
        for name, path in _sources(package):
            digest.update(f"{package}/{name}".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _sources(package: str) -> list[tuple[str, Path]]:
    """The .py files of a package (or the file of a module), by name within it; none if it is not found."""
    try:
        spec = find_spec(package)
    except (ImportError, ValueError):  # e.g. __main__ of an interactive session
        spec = None
    if spec is None:
        return []
    if spec.submodule_search_locations:
        return [(str(p.relative_to(root)), p) for root in map(Path, spec.submodule_search_locations)
                for p in sorted(root.rglob("*.py"))]
    return [(Path(spec.origin).name, Path(spec.origin))] if spec.origin and spec.origin.endswith(".py") else []


def packages_of(planner) -> tuple[str, ...]:
    """The packages whose code a run of `planner` depends on: ours, and a plug-in planner's own."""
    return tuple(dict.fromkeys(("nbsdmpc", "baselines", type(planner).__module__.split(".")[0])))


def run_key(scenario, n_steps: int, planner) -> str | None:
    """What a checkpoint must match: the scenario, the steps to fly and the planner as built, before `reset`
    (None, said on stderr, for a planner that cannot be pickled: the run flies without checkpoints)."""
    try:
        return hashlib.sha256(dumps((scenario, n_steps, planner))).hexdigest()
    except Exception as exc:
        print(f"checkpoints off: the planner cannot be pickled: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None


def save(path: Path, key: str, state: dict) -> None:
    """Write `state` (the loop's variables, planner included) as the checkpoint of the run `key`."""
    from nbsdmpc.io.files import atomic_open
    code = code_fingerprint(packages_of(state["planner"]))
    data = dumps({"format": FORMAT, "code": code, "key": key, "state": state})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def load(path: Path, key: str, packages: tuple[str, ...] = ("nbsdmpc", "baselines")) -> dict | None:
    """The loop state saved at `path` for the run `key` under the code of `packages`, or None (no file; or
    one of other code, of another run or unreadable: said on stderr, and the run starts over)."""
    if not path.exists():
        return None
    try:
        saved = loads(path.read_bytes())
    except Exception as exc:  # truncated, or classes that changed shape: fly from the start
        return _ignored(path, f"it cannot be read ({type(exc).__name__}: {exc})")
    if saved.get("format") != FORMAT or saved.get("code") != code_fingerprint(packages):
        return _ignored(path, "it was written by other code")
    if saved.get("key") != key:
        return _ignored(path, "it belongs to another scenario or planner setting")
    print(f"{path}: resuming the run at step {saved['state']['k']}", file=sys.stderr, flush=True)
    return saved["state"]


def tidy(directory: Path) -> None:
    """Remove a study's checkpoint directory once no run in it is left to resume."""
    if directory.is_dir() and not any(directory.iterdir()):
        directory.rmdir()


class Saver:
    """Saves a run's loop every `every_s` seconds of wall time, with a line of progress on stderr when that
    is a log, not a terminal (which has the progress bar); a save that fails (a planner on Ray actors
    cannot be pickled) is said once on stderr, and the run flies on without checkpoints."""

    def __init__(self, checkpointing: Checkpointing, key: str, earlier_wall_s: float, n_steps: int):
        self.path, self.every_s, self.key, self.n_steps = checkpointing.path, checkpointing.every_s, key, n_steps
        self.started = self.last = time.perf_counter()
        self.earlier_wall_s = earlier_wall_s  # wall time of the run's sessions before this one
        self.failed = False

    def due(self) -> bool:
        return not self.failed and time.perf_counter() - self.last >= self.every_s

    def save(self, loop: dict) -> None:
        loop["wall_s"] = self.earlier_wall_s + time.perf_counter() - self.started
        try:
            save(self.path, self.key, loop)
        except Exception as exc:
            self.failed = True
            print(f"{self.path}: checkpoint not written, none will be: {type(exc).__name__}: {exc}",
                  file=sys.stderr, flush=True)
        else:
            if not sys.stderr.isatty():
                print(f"{self.path}: saved at step {loop['k']} of {self.n_steps}, {loop['wall_s']:.0f} s flown",
                      file=sys.stderr, flush=True)
        self.last = time.perf_counter()


def _ignored(path: Path, why: str) -> None:
    print(f"{path}: checkpoint not resumed: {why}; flying from the start", file=sys.stderr, flush=True)
    return None
