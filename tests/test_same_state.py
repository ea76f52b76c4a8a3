"""benchmarks/bargaining_same_state.py: variants flown from one state, measured against one reference."""

import importlib.util
import os
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bargaining_same_state.py"


def _module():
    spec = importlib.util.spec_from_file_location("bargaining_same_state", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(not hasattr(os, "fork"), reason="forks the planner")
def test_variants_from_one_state_against_one_reference():
    """Two copies of the default from the same state fly the same outcome (the fork keeps the planner's
    whole state), every gap is >= 0 against the shared reference, and Gauss-Seidel is compared too."""
    bench = _module()
    assert bench.parse_variant("gs:mode=gauss-seidel,max_iterations=20,rational_best=true") == (
        "gs", {"mode": "gauss-seidel", "max_iterations": 20, "rational_best": True})
    rows = bench.run("antipodal_circle", 6, range(100, 101), {"a": {}, "b": {}, "gs": {"mode": "gauss-seidel"}})
    assert {r["variant"] for r in rows} == {"a", "b", "gs"} and {r["step"] for r in rows} == {100}
    gap = {r["variant"]: r["gap"] for r in rows}
    assert gap["a"] == gap["b"]
    assert all(g >= 0 for g in gap.values())
    assert len(bench.summary(rows, ["a", "b", "gs"])) == 3
