"""Peak memory of a run: this process and every process it started (worker processes, a local Ray's daemons
and actors), as the sum of their proportional set sizes (PSS: a page shared by k processes counts 1/k in each,
so forked workers are not counted twice). Linux only (/proc); elsewhere the peak is None."""

from __future__ import annotations

import os
import threading
from pathlib import Path

PROC = Path("/proc")


def descendants(root: int) -> list[int]:
    """`root` and every process below it, from the parent ids in /proc/*/stat."""
    children: dict[int, list[int]] = {}
    for entry in PROC.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # the process ended while we looked
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])  # the name in (...) may hold spaces
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


def pss_mb(pid: int) -> float:
    """The process's proportional set size (MB); 0 when it is gone or unreadable."""
    try:
        for line in (PROC / str(pid) / "smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return 0.0


def tree_pss_mb(root: int | None = None) -> float:
    """The summed PSS (MB) of `root` (default: this process) and its descendants."""
    return sum(pss_mb(pid) for pid in descendants(os.getpid() if root is None else root))


class PeakMemory:
    """`with PeakMemory() as m: ...` samples the process tree's summed PSS every `period_s` seconds in a
    thread (which only reads /proc); `m.peak_mb` is the largest sample, None where /proc has no PSS."""

    def __init__(self, period_s: float = 0.25):
        self.period_s = period_s
        self.peak_mb: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> PeakMemory:
        if (PROC / str(os.getpid()) / "smaps_rollup").exists():
            self.peak_mb = tree_pss_mb()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(self.period_s):
            self.peak_mb = max(self.peak_mb or 0.0, tree_pss_mb())

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self.peak_mb = max(self.peak_mb or 0.0, tree_pss_mb())
