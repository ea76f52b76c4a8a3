"""The layering of docs/modules.md holds: the package's runtime imports (module level and inside functions;
type-only imports under `if TYPE_CHECKING:` excluded) form no circle, the core imports no baseline, and
nothing outside tests edits sys.path."""

import ast
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def runtime_imports(path: Path) -> set[str]:
    """Every module named by an import statement of `path` outside `if TYPE_CHECKING:` blocks."""
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return names


def import_graph() -> dict[str, set[str]]:
    """nbsdmpc module -> the nbsdmpc modules it imports at run time (names resolved to modules)."""
    modules = {module_name(p): p for p in (ROOT / "nbsdmpc").rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for imported in runtime_imports(path):
            while imported and imported not in modules:
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                targets.add(imported)
        graph[name] = targets
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles a depth-first search meets (empty: the graph is acyclic)."""
    state, stack, found = {}, [], []

    def dfs(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                dfs(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            dfs(node)
    return found


def test_the_package_has_no_import_circle():
    assert circles(import_graph()) == []


def test_the_circle_finder_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def test_the_core_imports_no_baseline():
    for path in (ROOT / "nbsdmpc").rglob("*.py"):
        names = {n for n in runtime_imports(path) if n == "baselines" or n.startswith("baselines.")}
        assert not names, f"{path.relative_to(ROOT)} imports {sorted(names)}"


def test_nothing_outside_tests_edits_sys_path():
    found = subprocess.run(["git", "grep", "-n", "sys.path.insert", "--", ".", ":!tests"], cwd=ROOT,
                           capture_output=True, text=True)
    assert found.returncode == 1, found.stdout or found.stderr  # 1: git grep matched nothing
