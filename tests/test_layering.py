"""The import graph flows one way (DEVELOPERS.md): checked on every module's source."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: hw_interface (the declared state/command types, backend errors, capability protocols)
#: sits below the bottom layer: every package, the bottom one included, may import it.
LAYER = {"hw_interface": -1, "arm": 0, "power": 0, "robot_link": 0, "safety": 1, "sim_backend": 1, "policy_runtime": 2,
         "training": 3, "telemetry": 3, "analysis": 3, "service": 4, "cli": 5}


def _imports(path: Path):
    """(module, is_top_level) for every import in a file."""
    tree = ast.parse(path.read_text())
    top = set(id(n) for n in tree.body)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, id(node) in top
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, id(node) in top


FILES = [p for pkg in LAYER for p in sorted((REPO / pkg).rglob("*.py"))]


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(REPO)))
def test_imports_flow_downwards(path):
    pkg = path.relative_to(REPO).parts[0]
    for mod, top_level in _imports(path):
        root = mod.split(".")[0]
        if root in LAYER and root != pkg:
            if pkg == "service" and root == "training":
                assert path.name == "cli.py" and not top_level, f"{path}: service imports training ({mod})"
                continue
            assert LAYER[root] < LAYER[pkg] or (LAYER[root] == LAYER[pkg] == 1 and False), \
                f"{path.relative_to(REPO)} imports {mod} (layer {LAYER[root]} >= {LAYER[pkg]})"
        if pkg in ("power", "safety"):
            assert root not in ("torch", "fastapi", "starlette"), f"{path}: {pkg} imports {mod}"


def test_backends_do_not_import_the_loop():
    for path in list((REPO / "sim_backend").rglob("*.py")) + list((REPO / "robot_link").rglob("*.py")):
        for mod, _ in _imports(path):
            assert not mod.startswith("policy_runtime"), f"{path} imports {mod}"
