"""Mutation testing of the core modules with mutmut, each module against its own tests (issue #23).

    pip install -e ".[test,mutation]"
    python reports/mutation/make_report.py [MODULE ...]    # default: every module of MODULES
    python reports/mutation/make_report.py --report         # report.md again after editing reasons.csv

Each module is mutated in a fresh copy of the project (under /tmp) whose pyproject.toml gets a [tool.mutmut]
table that mutates only that module and runs only the test files listed for it; mutmut runs, per mutant, the
tests that cover the mutated function. Counts per module go to summary.csv (merged with the modules not re-run),
every mutant not killed (survived, timeout, no tests) with its changed line to survivors.csv, and report.md lists
them with the reason kept by hand in reasons.csv. Modules in SAMPLE are measured on a seeded sample of their
mutants. A habit, not a CI gate: slow (minutes per module on 2 cores) and on demand.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import math
import os
import platform
import random
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

# module (or package directory) -> its own test files (unit level; closed-loop tests are left out, so a score
# is what the module's own tests kill: tests elsewhere may kill more)
MODULES: dict[str, list[str]] = {
    "nbsdmpc/check/safety.py": ["tests/test_safety.py", "tests/test_safety_inputs.py"],
    "nbsdmpc/check/metrics.py": ["tests/test_metrics.py"],
    "nbsdmpc/problem/assignment.py": ["tests/test_assignment.py"],
    "nbsdmpc/models": ["tests/test_models.py"],
    "nbsdmpc/ocp/local.py": ["tests/test_gn_sqp.py", "tests/test_hard_constraints.py"],
    "nbsdmpc/planners/nbs.py": ["tests/test_bargaining.py", "tests/test_nash_bargaining.py"],
}
# mutmut's string mutations (case changes, XX..XX wrapping) rewrite mostly error-message wording, which the bad-input
# tests check only in part (the file, key and expectation); they are left out and the report says so
DISABLED = ("string.lower", "string.upper", "string.wrap")
COPIED = ["baselines/", "scenarios/", "reports/", "docs/", "examples/", "benchmarks/", "README.md"]  # into mutmut's mutants/
STATUSES = ("killed", "survived", "no tests", "timeout", "suspicious", "skipped", "segfault", "caught by type check",
            "not checked")
NOT_KILLED = ("survived", "timeout", "no tests")  # listed in survivors.csv, each to be explained in reasons.csv
FIELDS = ["module", "mutants", *[s.replace(" ", "_") for s in STATUSES], "killed_pct", "sample", "ci95", "tests", "run_at",
          "minutes"]
# modules whose tests are closed-loop runs (tens of seconds each): a seeded sample of this many mutants is tested,
# and the killed share is reported with its 95 % (Wilson) interval
SAMPLE = {"nbsdmpc/ocp/local.py": 120, "nbsdmpc/planners/nbs.py": 80}


def mutmut_table(module: str, tests: list[str]) -> str:
    """The [tool.mutmut] table that mutates `module` only and runs `tests` only (TOML lists written as JSON)."""
    pattern = module if module.endswith(".py") else module + "/*"
    keys = {"source_paths": ["nbsdmpc/"], "only_mutate": [pattern], "also_copy": COPIED,
            "disable_mutation_types": list(DISABLED), "pytest_add_cli_args_test_selection": tests,
            "pytest_add_cli_args": ["-q", "-p", "no:cacheprovider"]}
    return "\n[tool.mutmut]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in keys.items())


def copy_project(module: str, tests: list[str]) -> Path:
    """A copy of the committed project files with the module's [tool.mutmut] table."""
    work = Path(tempfile.mkdtemp(prefix="nbsdmpc-mutation-"))
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in files:  # every tracked file: some tests read committed reports and docs
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, work / name)
    with open(work / "pyproject.toml", "a") as f:
        f.write(mutmut_table(module, tests))
    return work


def results(work: Path) -> list[tuple[str, str]]:
    """(mutant, status) of every mutant mutmut made."""
    out = subprocess.run(["mutmut", "results", "--all", "true"], cwd=work, capture_output=True, text=True).stdout
    return [(m.group(1), m.group(2).strip()) for m in re.finditer(r"^\s*(\S+):\s*(.+)$", out, re.M)]


def changed_line(work: Path, mutant: str) -> str:
    """The first added line of `mutmut show`: what the surviving mutant changed."""
    diff = subprocess.run(["mutmut", "show", mutant], cwd=work, capture_output=True, text=True).stdout
    added = [line[1:].strip() for line in diff.splitlines() if line.startswith("+") and not line.startswith("+++")]
    return added[0] if added else ""


def generated_mutants(work: Path, module: str) -> list[str]:
    """Names of every mutant mutmut generated for `module` (read from its mutated copy under mutants/)."""
    source = work / "mutants" / module
    names = []
    for path in [source] if module.endswith(".py") else sorted(source.rglob("*.py")):
        dotted = ".".join(path.relative_to(work / "mutants").with_suffix("").parts).removesuffix(".__init__")
        names += [f"{dotted}.{m}" for m in re.findall(r"^\s*def (x\S*?__mutmut_\d+)\(", path.read_text(), re.M)]
    return names


def run_mutmut(work: Path, *names: str) -> None:
    subprocess.run(["mutmut", "run", "--max-children", "1", *names], cwd=work, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)


def sampled(work: Path, module: str, size: int) -> tuple[list[str], int]:
    """A seeded sample of the module's mutants and how many there are: mutmut first generates them all and
    records which tests cover what (a run for a name that matches nothing stops there), then only the sample
    is tested."""
    run_mutmut(work, module.removesuffix(".py").replace("/", ".") + ".x__no_such_mutant__")
    names = generated_mutants(work, module)
    return sorted(random.Random(0).sample(names, min(size, len(names)))), len(names)


def wilson(killed: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a killed share estimated from a sample of n mutants."""
    if n == 0:
        return 0.0, 100.0
    p = killed / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return 100 * (centre - half) / (1 + z * z / n), 100 * (centre + half) / (1 + z * z / n)


def run_module(module: str) -> tuple[dict, list[dict]]:
    tests = MODULES[module]
    work = copy_project(module, tests)
    start = dt.datetime.now(dt.timezone.utc)
    chosen, generated = sampled(work, module, SAMPLE[module]) if module in SAMPLE else ([], 0)
    run_mutmut(work, *chosen)
    found = [(m, st) for m, st in results(work) if not chosen or m in chosen]
    counts = {s: sum(1 for _, st in found if st == s) for s in STATUSES}
    if found and counts["not checked"] == len(found):
        raise SystemExit(f"{module}: mutmut checked no mutant (its clean test run failed?); run `mutmut run` in {work}")
    total = len(found)
    row = {"module": module, "mutants": total, **{s.replace(" ", "_"): counts[s] for s in STATUSES},
           "killed_pct": f"{100 * counts['killed'] / max(total - counts['no tests'], 1):.1f}",
           "sample": f"{len(chosen)} of {generated}" if chosen else "all",
           "ci95": "{:.0f}-{:.0f}".format(*wilson(counts["killed"], total - counts["no tests"])) if chosen else "",
           "tests": " ".join(tests), "run_at": start.strftime("%Y-%m-%d %H:%M UTC"),
           "minutes": f"{(dt.datetime.now(dt.timezone.utc) - start).total_seconds() / 60:.1f}"}
    survivors = [{"module": module, "mutant": m, "status": st,
                  "changed_line": changed_line(work, m) if st != "no tests" else ""}  # listed by function
                 for m, st in found if st in NOT_KILLED]
    shutil.rmtree(work, ignore_errors=True)
    return row, survivors


def merged(path: Path, new: list[dict], done: set[str], key) -> list[dict]:
    """Rows of the CSV at `path` whose module is not in `done` (re-run), and the new rows."""
    old = list(csv.DictReader(open(path))) if path.exists() else []
    return sorted([r for r in old if r["module"] not in done] + new, key=key)


def function_of(mutant: str) -> str:
    """'nbsdmpc.models.base.xǁModelǁstep__mutmut_3' -> 'Model.step'; 'nbsdmpc.check.metrics.x_compute__mutmut_8' -> 'compute'."""
    name = mutant.rsplit(".", 1)[-1].split("__mutmut_")[0]
    return ".".join(part for part in name.split("ǁ")[1:]) if "ǁ" in name else name.removeprefix("x_")


def reasons() -> dict[tuple[str, str], str]:
    """(module, mutant or function) -> why it is not killed, from the hand-kept reasons.csv."""
    path = HERE / "reasons.csv"
    rows = list(csv.DictReader(open(path))) if path.exists() else []
    return {(r["module"], r["mutant"]): r["reason"] for r in rows}


def write_report(summary: list[dict], survivors: list[dict]) -> None:
    why = reasons()
    lines = ["# Mutation testing (mutmut)", "",
             "Regenerate: `python reports/mutation/make_report.py [MODULE ...]` (needs `pip install -e \".[test,mutation]\"`).",
             "Each module is mutated alone and tested by the files in the table (mutmut runs, per mutant, the tests that",
             "cover the mutated function). Killed % = killed / (mutants with tests). Every mutant not killed is in",
             "`survivors.csv` with its changed line and below with the reason from `reasons.csv` (by mutant, or by",
             "function for a whole function's mutants). String mutations "
             f"({', '.join(DISABLED)}) are off: they rewrite error-message wording.",
             "",
             f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}.", "",
             "| module | mutants tested | killed | survived | timeout | no tests | killed % (of tested) | 95 % interval "
             "| killed % (of all) | tests | run | minutes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        share = 100 * int(r["killed"]) / max(int(r["mutants"]), 1)
        tested = r["mutants"] if (r.get("sample") or "all") == "all" else f"{r['mutants']} (sample of {r['sample'].split()[-1]})"
        lines.append(f"| `{r['module']}` | {tested} | {r['killed']} | {r['survived']} | {r['timeout']} | "
                     f"{r['no_tests']} | {r['killed_pct']} | {r.get('ci95') or 'all tested'} | {share:.1f} | {r['tests']} "
                     f"| {r['run_at']} | {r['minutes']} |")
    for module in sorted({s["module"] for s in survivors}):
        rows = [s for s in survivors if s["module"] == module]
        lines += ["", f"## `{module}`: not killed", "", "| mutant | status | changed line | reason |", "|---|---|---|---|"]
        for s in rows:
            if s.get("status", "survived") != "no tests":
                reason = why.get((module, s["mutant"])) or why.get((module, function_of(s["mutant"])), "**unexplained**")
                changed = s["changed_line"].replace("|", "\\|")
                lines.append(f"| `{s['mutant'].rsplit('.', 1)[-1]}` | {s['status']} | `{changed}` | {reason} |")
        untested = sorted({function_of(s["mutant"]) for s in rows if s.get("status") == "no tests"})
        for name in untested:  # one row per function: mutmut saw no test call it
            count = sum(function_of(s["mutant"]) == name for s in rows if s.get("status") == "no tests")
            lines.append(f"| `{name}` ({count} mutants) | no tests | | {why.get((module, name), '**unexplained**')} |")
    (HERE / "report.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    if argv == ["--report"]:  # report.md again from the CSVs and reasons.csv, nothing re-run
        write_report(*(list(csv.DictReader(open(HERE / name))) for name in ("summary.csv", "survivors.csv")))
        return 0
    modules = argv or list(MODULES)
    unknown = [m for m in modules if m not in MODULES]
    if unknown:
        print(f"unknown module {unknown[0]}: expected one of {', '.join(MODULES)}", file=sys.stderr)
        return 2
    if shutil.which("mutmut") is None:
        print('mutmut not found: pip install -e ".[test,mutation]"', file=sys.stderr)
        return 2
    rows, survivors = [], []
    for module in modules:
        row, surv = run_module(module)
        rows.append(row)
        survivors.extend(surv)
        done = {r["module"] for r in rows}
        summary = merged(HERE / "summary.csv", rows, done, key=lambda r: r["module"])
        kept = merged(HERE / "survivors.csv", survivors, done, key=lambda r: (r["module"], r["mutant"]))
        for path, data, fields in ((HERE / "summary.csv", summary, FIELDS),
                                   (HERE / "survivors.csv", kept, ["module", "mutant", "status", "changed_line"])):
            with open(path, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields)
                writer.writeheader()
                writer.writerows(data)
        write_report(summary, kept)
        print(f"{module}: {row['killed']} of {row['mutants']} killed ({row['killed_pct']} %), {row['minutes']} min")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
