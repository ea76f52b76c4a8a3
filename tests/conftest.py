"""Small scenarios written as real TOML files for the tests."""

from pathlib import Path

import pytest


def unicycle_header(name: str, horizon: int, duration: float, seed: int, half: float = 60.0) -> str:
    """The TOML of a unicycle show with seed 003's limits, up to [agents]: shared by the test scenarios."""
    return f"""\
name = "{name}"
model = "unicycle"
dt = 0.1
horizon = {horizon}
duration = {duration}
seed = {seed}
goal_tolerance = 1.0

[limits]
v_max = 10.0
dv_max = 2.0
omega_max = 1.0

[safety]
d_safe = 5.0

[workspace]
min = [-{half}, -{half}, 0.0]
max = [{half}, {half}, 200.0]

"""


def double_integrator_header(name: str, duration: float,
                             box: tuple = ((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0))) -> str:
    """The TOML of a double-integrator show (d_safe 0.35 m, downwash 2) in `box`, up to [agents]."""
    return f"""\
name = "{name}"
model = "double_integrator"
dt = 0.2
horizon = 15
duration = {duration}
seed = 5
goal_tolerance = 0.05

[limits]
v_max = 2.0
a_max = 1.0

[safety]
d_safe = 0.35
downwash = 2.0

[workspace]
min = {list(box[0])}
max = {list(box[1])}

"""


TINY_UNICYCLE = unicycle_header("tiny", 20, 12.0, 3) + """\
[agents]
count = 2
start = { pattern = "points", positions = [[-20.0, 0.0, 100.0], [20.0, 0.0, 100.0]] }

[[show]]
at = 6.0
formation = { pattern = "points", positions = [[20.0, 0.0, 100.0], [-20.0, 0.0, 100.0]] }

[assignment]
method = "fixed"

[planner.decentral]
workers = 1
"""

TINY_DI = double_integrator_header("tiny_di", 10.0) + """\
[agents]
count = 4
start = { pattern = "random", separation = 0.75 }

[[show]]
at = 0.0
formation = { pattern = "random", separation = 0.75 }
profile = "step"

[planner.decentral]
workers = 1
"""


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def tiny_unicycle(tmp_path) -> Path:
    return write(tmp_path, TINY_UNICYCLE, "tiny.toml")


@pytest.fixture
def tiny_di(tmp_path) -> Path:
    return write(tmp_path, TINY_DI, "tiny_di.toml")
