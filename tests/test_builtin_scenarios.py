"""Every built-in scenario passes its own check (exit 0) with nbs and decentral at its default size.

The quick ones run in CI; the rest are marked slow (`pytest -m slow`, about 40 min on 2 cores). The same
runs with their figures are in reports/safety/ (python reports/safety/make_report.py)."""

import pytest

from nbsdmpc.cli import main
from nbsdmpc.problem.scenario import builtin_names

QUICK = {"seed000_square_obstacles", "seed000_triangle_dynamic"}


def _cases():
    for name in builtin_names():
        for planner in ("nbs", "decentral"):
            marks = () if name in QUICK else (pytest.mark.slow,)
            yield pytest.param(name, planner, marks=marks, id=f"{name}-{planner}")


@pytest.mark.parametrize("name, planner", list(_cases()))
def test_builtin_scenario_passes_its_check(name, planner, tmp_path):
    assert main(["run", name, "--planner", planner, "--out", str(tmp_path / "run")]) == 0
