"""The house a newcomer can walk (issue: one tick owner): no import circles, no module
reading another's private names, no source file over 600 lines, no analysis in service/."""

import ast
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The project's packages: every top-level folder with an __init__.py that pyproject ships.
PACKAGES = sorted(p.parent.name for p in REPO.glob("*/__init__.py") if p.parent.name not in ("tests", "docs"))
#: Largest source file [lines] (a file over ~600 lines usually holds two things).
MAX_LINES = 600
#: Private names of the standard library that are its documented API (os._exit: exit
#: without cleanup in a forked child; sys._getframe).
STDLIB_PRIVATE_API = {("os", "_exit"), ("sys", "_getframe")}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            rel = path.relative_to(REPO).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an import names (the longest known prefix), or None."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts.pop()
    return None


def _edges() -> dict[str, set[str]]:
    """module -> the project modules it imports, anywhere in it (lazy imports too)."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
            for t in targets:
                r = _resolve(t)
                if r is not None and r != mod and not mod.startswith(r + "."):  # a package's own __init__ is its parent
                    graph[mod].add(r)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    sys.setrecursionlimit(10_000)
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    assert _cycles(_edges()) == []


def test_the_circle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _private_uses(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("self", "cls"):
                continue
            if isinstance(base, ast.Name) and (base.id, node.attr) in STDLIB_PRIVATE_API:
                continue
            found.append(f"{path.relative_to(REPO)}:{node.lineno}: {ast.unparse(base)}.{node.attr}")
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}: from {node.module} import {a.name}")
    return found


def test_no_module_reads_another_modules_private_names():
    found = [f for path in MODULES.values() for f in _private_uses(path)]
    assert found == []


def test_the_private_name_check_sees_both_forms(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("from a.b import _c\nimport os\ndef f(loop):\n    os._exit(0)\n    return loop._tau_ff, self._ok\n")
    found = [f.split(": ", 1)[1] for f in _private_uses_at(p)]
    assert found == ["from a.b import _c", "loop._tau_ff"]


def _private_uses_at(path: Path) -> list[str]:
    global REPO
    saved, REPO = REPO, path.parent
    try:
        return _private_uses(path)
    finally:
        REPO = saved


@pytest.mark.parametrize("path", sorted(MODULES.values()), ids=lambda p: str(p.relative_to(REPO)))
def test_no_source_file_over_600_lines(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(REPO)}: {n} lines"


def test_service_holds_no_analysis_code():
    """Reports, statistics and figures are not the service's job: nothing in service/
    imports matplotlib or the analysis room."""
    for path in (REPO / "service").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
            for n in names:
                assert n.split(".")[0] not in ("matplotlib", "analysis"), f"{path.relative_to(REPO)} imports {n}"
