"""Peak memory of a process tree (nbsdmpc.studies.memory): children are found and counted, shared pages once."""

import os
import subprocess
import sys
import time

import pytest

from nbsdmpc.studies.memory import PROC, PeakMemory, descendants, tree_pss_mb

pytestmark = pytest.mark.skipif(not (PROC / "self" / "smaps_rollup").exists(), reason="needs Linux /proc PSS")

HOLD = "import numpy as np, time; a = np.ones(25_000_000); print('ready', flush=True); time.sleep({})"  # 200 MB


def test_a_child_and_its_memory_are_counted():
    child = subprocess.Popen([sys.executable, "-c", HOLD.format(3)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        assert child.pid in descendants(os.getpid())
        assert tree_pss_mb() > 200.0
    finally:
        child.kill()
        child.wait()
    assert child.pid not in descendants(os.getpid())


def test_peak_memory_sees_a_child_that_has_ended():
    with PeakMemory(period_s=0.05) as memory:
        before = tree_pss_mb()
        subprocess.run([sys.executable, "-c", HOLD.format(0.5)], check=True, capture_output=True)
        time.sleep(0.1)
    assert memory.peak_mb > before + 150.0  # the child's 200 MB, seen while it lived
    assert tree_pss_mb() < memory.peak_mb - 150.0
