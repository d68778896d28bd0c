"""``g1reach sim``: the MuJoCo robot emulator speaking unitree_hg over Zenoh."""

from __future__ import annotations

import argparse


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim_backend.emulator_cli import main as sim_main

    return sim_main(args.sim_args)


def add_sim(sub) -> None:
    """``sim`` (every argument goes to the emulator's own parser)."""
    # Every argument goes to the emulator's own parser (g1reach sim --help lists them).
    sm = sub.add_parser("sim", help="MuJoCo robot emulator speaking unitree_hg over Zenoh", add_help=False,
                        prefix_chars="\x00")
    sm.add_argument("sim_args", nargs=argparse.REMAINDER)
    sm.set_defaults(func=_cmd_sim)
