"""Time per step of NBS-DMPC bargaining modes on the benchmark's show (run from the repo root).

    python benchmarks/mode_cost.py --agents 100 --steps 200 --mode jacobi --mode schwarz

Flies `nbsdmpc bench`'s scaled star_to_spiral once per mode, one after the other in this process (same
machine, same load), with `--workers` processes, and prints one JSON line per mode: the bench's step-time
columns (median, p95, mean), iterations, collisions and the checked minimum separation. The run
directories go to `--out` (default runs/mode_cost).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from nbsdmpc.studies.bench import scaled_show, timed_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=100)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--mode", action="append", default=None, help="bargaining mode (repeat; default jacobi, schwarz)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/mode_cost"))
    args = parser.parse_args()
    print(json.dumps({"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}))
    for mode in args.mode or ["jacobi", "schwarz"]:
        row, _ = timed_run("nbs", scaled_show(args.agents), args.steps, args.out / mode,
                           {"workers": args.workers, "mode": mode})
        print(json.dumps({"mode": mode, **row}), flush=True)


if __name__ == "__main__":
    main()
