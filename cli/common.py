"""What the command groups share: the optional extras, the results-folder guard."""

from __future__ import annotations

import argparse
from pathlib import Path

#: Optional dependencies and the extra that installs them (pyproject.toml).
EXTRA_OF_MODULE = {"torch": "train", "stable_baselines3": "train", "tensorboard": "train"}
#: Longest wait for ``git ls-files`` when checking a results folder [s] (chosen: it answers in
#: milliseconds; a hung git must not hang the command).
GIT_LS_FILES_TIMEOUT_S = 10.0


def tracked_files(path: Path) -> list[str]:
    """Files under ``path`` that git tracks (none: ``path`` does not exist, is not in a git
    work tree, or git is not installed)."""
    if not path.exists():
        return []
    import subprocess

    where = path if path.is_dir() else path.parent
    try:
        r = subprocess.run(["git", "ls-files", "--", "." if path.is_dir() else path.name], cwd=where,
                           capture_output=True, text=True, timeout=GIT_LS_FILES_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return r.stdout.split() if r.returncode == 0 else []


def results_out(args: argparse.Namespace, default: str) -> str:
    """The output folder of a results command: ``--out``, else ``default``; refused while it
    holds committed (git-tracked) results, unless ``--force``: a run writes over them."""
    out = Path(args.out if args.out is not None else default)
    tracked = [] if args.force else tracked_files(out)
    if tracked:
        raise SystemExit(f"g1reach {args.command}: {out} holds {len(tracked)} committed file(s) (git-tracked, e.g. "
                         f"{tracked[0]}) that this run would overwrite; pass --out DIR for a new folder, or --force "
                         "to overwrite the committed results")
    return str(out)
