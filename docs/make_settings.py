"""Write docs/settings.md, the planner settings reference, from the planners' settings dataclasses."""

from pathlib import Path

from nbsdmpc.planners.base import BUILTIN_PLANNERS, planner_class
from nbsdmpc.problem.settings import markdown

PAGE = Path(__file__).with_name("settings.md")


def text() -> str:
    return markdown({name: planner_class(name).settings_tables for name in BUILTIN_PLANNERS})


if __name__ == "__main__":
    PAGE.write_text(text())
    print(f"wrote {PAGE}")
