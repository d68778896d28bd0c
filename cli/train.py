"""``g1reach train``, ``export``, ``curves``: the training companion (the ``train`` extra, imported
inside each command)."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_train(args: argparse.Namespace) -> int:
    from training.config import load_config
    from training.sac import train

    if args.resume:
        given = [f for f, v in (("--config", args.config), ("--learner", args.learner), ("--seed", args.seed),
                                ("--init-from", args.init_from)) if v is not None]
        if given:
            print(f"error: a resumed run keeps the config, learner and seed it started with: drop {' '.join(given)}",
                  file=sys.stderr)
            return 2
        cfg = None if args.steps is None else load_config(None, total_steps=args.steps)
        try:
            state = train(cfg, args.resume, resume=True)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    else:
        from training.sac import ForkError

        cfg = load_config(args.config, total_steps=args.steps, learner=args.learner)
        try:  # both raised before anything trains; any later error keeps its traceback
            state = train(cfg, args.out, seed=0 if args.seed is None else args.seed, init_from=args.init_from)
        except (ForkError, FileExistsError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    print(json.dumps(state.__dict__, indent=2))
    return 0


def _cmd_curves(args: argparse.Namespace) -> int:
    from training.curves import plot_learning_curves

    runs = []
    for spec in args.run:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"--run wants LABEL=PATH/progress.csv, got {spec!r}")
        runs.append((label, path))
    print(plot_learning_curves(runs, args.out, None if args.no_paper else args.paper_success))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from training.export import export_run

    try:
        card = export_run(args.run_dir, args.out, name=args.name, checkpoint=args.checkpoint,
                          eval_episodes=args.eval_episodes, eval_seed=args.eval_seed, overwrite=args.force)
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} and its card (sha256 {card['weights_sha256'][:12]})")
    return 0


def add_train(sub) -> None:
    """``train``."""
    tr = sub.add_parser("train", help="train the SAC actor (training companion)")
    tr.add_argument("--config", default=None, help="TOML overriding the paper's defaults")
    tr.add_argument("--steps", type=int, default=None, help="total environment steps")
    tr.add_argument("--seed", type=int, default=None, help="new runs only (default 0)")
    tr.add_argument("--learner", choices=("sb3", "sbx"), default=None,
                    help="SAC implementation (default: the config's, sb3); a resumed run keeps its own")
    tr.add_argument("--init-from", default=None,
                    help="new runs only: start from this run's last checkpoint and replay buffer, under the "
                         "config's fixed temperature (everything else must be the source's; --steps: the total)")
    g = tr.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", help="new run directory")
    g.add_argument("--resume", help="continue the run in this directory (with its replay buffer)")
    tr.set_defaults(func=_cmd_train)


def add_curves(sub) -> None:
    """``curves``."""
    cu = sub.add_parser("curves", help="learning curves of training runs side by side (progress.csv files)")
    cu.add_argument("--run", action="append", required=True, help="LABEL=PATH to a run's progress.csv (repeat)")
    cu.add_argument("--out", required=True, help="PNG to write")
    cu.add_argument("--paper-success", type=float, default=0.699, help="reference line [-] (paper tab:sim_results)")
    cu.add_argument("--no-paper", action="store_true", help="no reference line")
    cu.set_defaults(func=_cmd_curves)


def add_export(sub) -> None:
    """``export``."""
    ex = sub.add_parser("export", help="export a run's actor as a torch-only artifact with its card")
    ex.add_argument("run_dir")
    ex.add_argument("--out", required=True, help="artifact path, e.g. policy_runtime/models/NAME.pt")
    ex.add_argument("--name", default=None)
    ex.add_argument("--checkpoint", default="best", help="best, last, or a checkpoint .zip")
    ex.add_argument("--eval-episodes", type=int, default=1000)
    ex.add_argument("--eval-seed", type=int, default=2026, help="report seed (never a training/selection seed)")
    ex.add_argument("--force", action="store_true", help="write over an artifact already at --out")
    ex.set_defaults(func=_cmd_export)
