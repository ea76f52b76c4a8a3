"""Checkpoints of a closed-loop run, so a long flight survives a stop and resumes bit for bit.

A checkpoint pickles the whole loop: the step reached, the plant (its wind's random stream), the planner
with its solvers and warm starts (CasADi Functions pickle in CasADi's pickle context), and every step logged
so far. It is written between two steps, never at a stop (which may come mid-step), and atomically (a stop
mid-write keeps the previous one) and is valid only for the code,
scenario and planner options it was made with: anything else is flown from the start, with a warning.
Saving never changes what the run computes (tests/test_checkpoint.py resumes each planner bit for bit).
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from nbsdmpc.ocp.parallel import dumps, loads

FORMAT = 1


@dataclass(frozen=True)
class Checkpointing:
    """Where a run keeps its checkpoint and how often it writes one (seconds of wall time)."""

    path: Path
    every_s: float = 300.0


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of the Python sources of nbsdmpc and baselines: a checkpoint resumes only under its own code."""
    import baselines
    import nbsdmpc
    digest = hashlib.sha256()
    for package in (nbsdmpc, baselines):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def run_key(scenario, planner) -> str:
    """What a checkpoint must match: the scenario and the planner as built, before `reset`."""
    return hashlib.sha256(dumps((scenario, planner))).hexdigest()


def save(path: Path, key: str, state: dict) -> None:
    """Write `state` (the loop's variables, planner included) as the checkpoint of the run `key`."""
    from nbsdmpc.io.files import atomic_open
    data = dumps({"format": FORMAT, "code": code_fingerprint(), "key": key, "state": state})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def load(path: Path, key: str) -> dict | None:
    """The loop state saved at `path` for the run `key`, or None (no file; or one of other code, another
    run or unreadable: said on stderr, and the run starts over)."""
    if not path.exists():
        return None
    try:
        saved = loads(path.read_bytes())
    except Exception as exc:  # truncated, or classes that changed shape: fly from the start
        return _ignored(path, f"it cannot be read ({type(exc).__name__}: {exc})")
    if saved.get("format") != FORMAT or saved.get("code") != code_fingerprint():
        return _ignored(path, "it was written by other code")
    if saved.get("key") != key:
        return _ignored(path, "it belongs to another scenario or planner setting")
    return saved["state"]


def _ignored(path: Path, why: str) -> None:
    print(f"{path}: checkpoint not resumed: {why}; flying from the start", file=sys.stderr, flush=True)
    return None
