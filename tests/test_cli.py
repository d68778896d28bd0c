"""The CLI at the top of the graph: one module per command group, heavy imports inside the commands."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CLI_FILES = sorted((REPO / "cli").glob("*.py"))
#: Packages a command group may import at module level: the standard library's argparse
#: family and the CLI's own modules; everything else is imported inside the command.
TOP_LEVEL_OK = {"__future__", "argparse", "json", "sys", "pathlib", "cli"}


@pytest.mark.parametrize("path", CLI_FILES, ids=lambda p: p.name)
def test_cli_modules_import_their_dependencies_inside_the_command(path):
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            roots = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            roots = [(node.module or "").split(".")[0]]
        else:
            continue
        for root in roots:
            assert root in TOP_LEVEL_OK, f"{path.name} imports {root} at module level"


def test_the_parser_loads_neither_the_service_nor_training():
    code = ("import sys; from cli.main import build_parser; build_parser(); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'service', 'training', 'analysis', 'telemetry', "
            "'torch', 'fastapi', 'policy_runtime'}))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_a_missing_extra_is_one_line(monkeypatch, capsys):
    """A command whose extra is not installed says which extra in one line (exit 2)."""
    from cli import main as cli_main

    def needs_torch(args):
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    parser = cli_main.build_parser()
    args = parser.parse_args(["train", "--out", "x"])
    args.func = needs_torch
    monkeypatch.setattr(cli_main, "build_parser", lambda: type("P", (), {"parse_args": lambda self, a: args})())
    assert cli_main.main(["train", "--out", "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["g1reach train: needs torch, which the 'train' extra installs: pip install 'g1reach[train]'"]
