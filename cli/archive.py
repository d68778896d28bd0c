"""``g1reach archive recover``: per-trial MCAP archives."""

from __future__ import annotations

import argparse


def _cmd_archive_recover(args: argparse.Namespace) -> int:
    from telemetry.recovery import recover_archive

    r = recover_archive(args.file, args.out)
    state = "complete" if r.complete else f"truncated ({r.stop_reason})"
    last = f", last message at t = {r.last_t_s:.2f} s" if r.last_t_s is not None else ""
    print(f"{r.source}: {state}; wrote {r.output}: {r.messages} messages on {r.channels} channels, "
          f"{r.attachments} attachments, {r.metadata} metadata records{last}")
    return 0


def add_archive(sub) -> None:
    """``archive recover``."""
    ar = sub.add_parser("archive", help="per-trial MCAP archives")
    asub = ar.add_subparsers(dest="archive_command", required=True)
    arr = asub.add_parser("recover", help="rewrite a truncated MCAP archive (e.g. after a crash) into a valid one")
    arr.add_argument("file")
    arr.add_argument("--out", default=None, help="output MCAP; default FILE's stem + .recovered.mcap")
    arr.set_defaults(func=_cmd_archive_recover)
