"""Planner settings: the [planner.NAME] tables of a scenario file, checked against the frozen dataclasses that
declare them (one field per key: its type, its default, and its meaning in the field's comment).

Every planner class lists its dataclasses in `settings_tables`; `read_table` checks a table against their
defaults (unknown keys with a did-you-mean, types), the dataclass's `check(where)` the ranges, and
`markdown()` writes the settings reference of docs/settings.md from the same declarations."""

from __future__ import annotations

import inspect
import io
import math
import tokenize
from dataclasses import MISSING, fields

from nbsdmpc.errors import InputError, did_you_mean


def read_table(table: dict, defaults: dict, where: str) -> dict:
    """A settings table checked against its defaults (unknown keys, types); missing keys take defaults."""
    values = dict(defaults)
    for key, value in table.items():
        if key not in defaults:
            raise InputError(f"{where}.{key}: unknown key{did_you_mean(key, defaults)}; "
                             f"expected one of {', '.join(defaults)}")
        values[key] = _typed(value, defaults[key], f"{where}.{key}")
    return values


def read_settings(cls, table: dict, where: str, ignore: tuple[str, ...] = ()):
    """The settings dataclass `cls` (defaults = its field defaults, a `check(where)` method) from a
    [planner.NAME] table, the keys in `ignore` dropped first; checked."""
    defaults = {f.name: f.default for f in fields(cls)}
    settings = cls(**read_table({k: v for k, v in table.items() if k not in ignore}, defaults, where))
    settings.check(where)
    return settings


def _typed(value, default, key: str):
    """Check a planner setting against the type of its default."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InputError(f"{key}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{key}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise InputError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def describe(cls) -> list[tuple[str, str, str, str]]:
    """(key, type, default as TOML, meaning) of every field of a settings dataclass; the meaning is the
    comment on the field's line in the source ("" when there is none)."""
    comments: dict[str, str] = {}
    source = inspect.getsource(cls)
    last_name = None
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 4 and last_name is None:
            last_name = tok.string  # a field starts a line of the class body
        elif tok.type == tokenize.COMMENT and last_name is not None:
            comments.setdefault(last_name, tok.string.lstrip("# ").strip())
        elif tok.type in (tokenize.NEWLINE, tokenize.NL):
            last_name = None
    return [(f.name, type(f.default).__name__, _toml(f.default), comments.get(f.name, ""))
            for f in fields(cls) if f.default is not MISSING]


def _toml(value) -> str:
    """A default as it is written in a scenario file."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return f"{value:g}" if isinstance(value, float) else str(value)


def markdown(planners: dict[str, tuple[type, ...]]) -> str:
    """The settings reference: for each planner name, the keys of its [planner.NAME] table."""
    lines = ["# Planner settings", "",
             "Generated from the settings dataclasses (`python docs/make_settings.py`; `tests/test_docs.py` checks it is",
             "current). Every `[planner.NAME]` table of a scenario file is checked when the file loads, whichever",
             "planner runs: an unknown key or a wrong type is exit 2 with the file, key and expectation.", ""]
    for name, tables in planners.items():
        lines += [f"## `[planner.{name}]`", "", "| key | type | default | meaning |", "|---|---|---|---|"]
        for cls in tables:
            for key, kind, default, doc in describe(cls):
                lines.append(f"| `{key}` | {kind} | `{default}` | {doc.replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines)
