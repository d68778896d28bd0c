"""The package as installed: every data file the code loads is package data, and the
core dependencies carry no training stack (the robot PC installs them alone)."""

import fnmatch
import subprocess
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
TRAINING_ONLY = ("torch", "stable-baselines3", "tensorboard", "sbx-rl", "jax", "jaxlib", "flax", "optax")


def _tracked(pkg: str) -> list[str]:
    out = subprocess.run(["git", "ls-files", pkg], cwd=REPO, capture_output=True, text=True, check=True).stdout
    return [p for p in out.splitlines() if not p.endswith(".py")]


def test_every_tracked_data_file_of_a_package_is_package_data():
    data = PYPROJECT["tool"]["setuptools"]["package-data"]
    packages = [p.rstrip("*") for p in PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]]
    missing = []
    for pkg in packages:
        for path in _tracked(pkg):
            rel = Path(path)
            top = rel.parts[0]
            inside = str(Path(*rel.parts[1:]))
            if not any(fnmatch.fnmatch(inside, g) for g in data.get(top, [])):
                missing.append(path)
    assert not missing, f"not in [tool.setuptools.package-data]: {missing}"


def test_the_core_dependencies_have_no_training_stack():
    core = [d.split("==")[0].split(">")[0].strip().lower() for d in PYPROJECT["project"]["dependencies"]]
    assert not set(core) & set(TRAINING_ONLY)
    train = [d.split("==")[0].strip().lower() for d in PYPROJECT["project"]["optional-dependencies"]["train"]]
    assert set(TRAINING_ONLY) <= set(train)


def test_the_shipped_actors_have_their_torch_free_weights():
    models = REPO / "policy_runtime" / "models"
    for pt in models.glob("*.pt"):
        assert pt.with_suffix(".npz").is_file() and pt.with_suffix(".json").is_file(), pt
