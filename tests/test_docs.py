"""The README stays a front page (<= 15 KB) whose results are generated from the committed reports, and the
manual in docs/ is complete (every mkdocs page exists, every page is in the nav)."""

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_is_short_and_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 15_000
    commands = re.search(r"```bash\n(.*?)```", text, re.S).group(1).strip().splitlines()
    assert commands[0].startswith("pip install -e . && nbsdmpc ") and commands[1] == 'pip install -e ".[test]" && pytest'
    assert "pytest" in (ROOT / ".ci" / "run").read_text()


def test_readme_headline_is_generated_from_the_committed_reports():
    make = load(ROOT / "reports" / "make_readme.py")
    text = (ROOT / "README.md").read_text()
    block = text.split(make.BEGIN, 1)[1].split(make.END, 1)[0].strip()
    assert block == make.block().strip(), "run python reports/make_readme.py"


def test_every_docs_page_is_in_the_mkdocs_nav_and_exists():
    nav = re.findall(r":\s*(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert set(nav) == pages, (set(nav) ^ pages)
    readme_links = set(re.findall(r"\(docs/(\S+?\.md)\)", (ROOT / "README.md").read_text()))
    assert readme_links <= pages and readme_links >= pages - {"index.md"}


def test_links_between_docs_pages_resolve_inside_docs():
    """What `mkdocs build --strict` refuses: a relative link from a page to a file outside docs/ or missing."""
    for page in (ROOT / "docs").glob("*.md"):
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            path = (page.parent / target).resolve()
            assert path.is_relative_to(ROOT / "docs") and path.exists(), f"{page.name}: link to {target}"


def test_settings_page_is_generated_from_the_declarations_and_every_key_has_a_meaning():
    make = load(ROOT / "docs" / "make_settings.py")
    assert (ROOT / "docs" / "settings.md").read_text() == make.text(), "run python docs/make_settings.py"
    from nbsdmpc.planners.base import BUILTIN_PLANNERS, planner_class
    from nbsdmpc.problem.settings import describe
    for name in BUILTIN_PLANNERS:
        for cls in planner_class(name).settings_tables:
            undocumented = [key for key, _, _, doc in describe(cls) if not doc]
            assert not undocumented, f"{cls.__name__}: give these fields a comment: {undocumented}"


def test_results_page_is_generated_from_the_committed_reports():
    make = load(ROOT / "reports" / "make_results.py")
    assert (ROOT / "docs" / "results.md").read_text() == make.text(), "run python reports/make_results.py"
