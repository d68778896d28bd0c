"""``g1reach serve``: the reach service."""

from __future__ import annotations

import argparse


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.server import serve

    return serve(args.config, backend=args.backend, host=args.host, port=args.port,
                 zenoh_listen=args.zenoh_listen, zenoh_connect=args.zenoh_connect, plant_path=args.plant)


def add_serve(sub) -> None:
    """``serve``."""
    sv = sub.add_parser("serve", help="run the reach service (HTTP API, trials, telemetry)")
    sv.add_argument("--backend", choices=["mujoco", "kinematic", "zenoh"], default=None)
    sv.add_argument("--host", default=None)
    sv.add_argument("--port", type=int, default=None)
    sv.add_argument("--config", default=None, help="TOML settings file (G1REACH_* environment variables override it)")
    sv.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh backend: endpoint to listen on (repeatable)")
    sv.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh backend: endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)")
    sv.add_argument("--plant", default=None, metavar="FILE",
                    help="MuJoCo backend: plant specification TOML (the robot differs from the controller's model)")
    sv.set_defaults(func=_cmd_serve)
