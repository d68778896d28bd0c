"""The import graph flows one way (DEVELOPERS.md): checked on every module's source."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: hw_interface (the declared state/command types, backend errors, capability protocols)
#: sits below the bottom layer: every package, the bottom one included, may import it.
LAYER = {"hw_interface": -1, "arm": 0, "power": 0, "robot_link": 0, "safety": 1, "sim_backend": 1, "policy_runtime": 2,
         "training": 3, "telemetry": 3, "analysis": 4, "service": 4, "cli": 5}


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
            # the CLI (layer 5) is above both: the service never imports the training companion
            assert not (pkg == "service" and root == "training"), f"{path}: service imports training ({mod})"
            assert LAYER[root] < LAYER[pkg] or (LAYER[root] == LAYER[pkg] == 1 and False), \
                f"{path.relative_to(REPO)} imports {mod} (layer {LAYER[root]} >= {LAYER[pkg]})"
        if pkg in ("power", "safety"):
            assert root not in ("torch", "fastapi", "starlette"), f"{path}: {pkg} imports {mod}"


def test_backends_do_not_import_the_loop():
    for path in list((REPO / "sim_backend").rglob("*.py")) + list((REPO / "robot_link").rglob("*.py")):
        for mod, _ in _imports(path):
            assert not mod.startswith("policy_runtime"), f"{path} imports {mod}"


#: What a backend can do besides ``hw_interface.Backend``, by name: the members of the
#: capability protocols (``isinstance(backend, BlendBackend)`` asks for one).
CAPABILITY_NAMES = {
    name for proto in ("StreamingBackend", "BlendBackend", "BatteryBackend", "LinkStatsBackend", "SimulatedPlant")
    for cls in [getattr(__import__("hw_interface"), proto)]
    for name in [*vars(cls), *getattr(cls, "__annotations__", {})] if not name.startswith("_")
}


def _capability_probes(source: str) -> list[str]:
    """``getattr``/``hasattr`` calls on a backend (the first argument's source names one)
    for a capability name."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr") \
                and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant) \
                and node.args[1].value in CAPABILITY_NAMES and "backend" in ast.unparse(node.args[0]).lower():
            found.append((node.lineno, f"{node.lineno}: {ast.unparse(node)}"))
    return [text for _, text in sorted(found)]


def test_no_module_probes_a_backend_for_a_capability():
    assert {"has_blend", "write_blend", "arm_sdk_weight", "wait_for_state", "state_age_s", "battery_samples",
            "true_state", "seek_episode", "contacts", "saturation_fraction", "power_sensor"} <= CAPABILITY_NAMES
    packages = sorted(p.parent for p in REPO.glob("*/__init__.py") if p.parent.name not in ("tests", "docs"))
    found = [f"{path.relative_to(REPO)}:{probe}" for pkg in packages for path in sorted(pkg.rglob("*.py"))
             for probe in _capability_probes(path.read_text())]
    assert found == [], "ask isinstance(backend, <hw_interface capability protocol>) instead"
    assert _capability_probes('if callable(getattr(self.backend, "state_age_s", None)): pass\n'
                              'hasattr(backend, "has_blend")\ngetattr(self, "config")\n') == [
        '1: getattr(self.backend, \'state_age_s\', None)', "2: hasattr(backend, 'has_blend')"]
