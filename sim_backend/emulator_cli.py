"""``g1reach sim`` (``python -m sim_backend.emulator_cli``): the robot emulator on Zenoh
until SIGINT/SIGTERM or ``--duration``, printing its counters."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from hw_interface import BackendError
from power.model import load_power_params
from power.thermal import ThermalParams
from robot_link import hg_codec as hg
from robot_link.transport import LinkConfig, TransportError
from sim_backend.emulator_config import CLI_RECORD_COMMANDS, DEFAULT_LISTEN_ENDPOINT, DEFAULT_SOC_PCT, N_ARM, EmulatorConfig
from sim_backend.plant import load_plant
from sim_backend.robot_emulator import RobotEmulator


def _joint_index(name: str) -> int:
    from arm.model import JOINT_NAMES

    if name not in JOINT_NAMES:
        raise argparse.ArgumentTypeError(f"unknown joint {name!r}; one of {', '.join(JOINT_NAMES)}")
    return JOINT_NAMES.index(name)


def _joint_value(text: str) -> tuple[int, float]:
    """``JOINT=CELSIUS`` -> (joint index, value)."""
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected JOINT=CELSIUS")
    try:
        return _joint_index(name), float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _motorstate_event(text: str) -> tuple[int, int, float]:
    """``JOINT=BITS@SECONDS`` -> (joint index, bits, seconds); BITS decimal or 0x-hex."""
    name, sep, rest = text.partition("=")
    bits, at, seconds = rest.partition("@")
    if not sep or not at:
        raise argparse.ArgumentTypeError(f"{text!r}: expected JOINT=BITS@SECONDS")
    try:
        return _joint_index(name), int(bits, 0), float(seconds)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g1reach sim",
                                description="MuJoCo G1 left arm speaking unitree_hg over Zenoh (robot emulator)")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"locator to listen on (repeatable; default {DEFAULT_LISTEN_ENDPOINT})")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="locator to connect to (repeatable), e.g. a zenoh router")
    p.add_argument("--key-prefix", default=None, help="bridge partition/scope prefixed to rt/... keys")
    p.add_argument("--q0", type=float, nargs=N_ARM, default=None, metavar="RAD", help="initial pose, 7 joint angles [rad]")
    p.add_argument("--print-every", type=float, default=None, metavar="SECONDS", help="print the counters periodically")
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS", help="stop after this long")
    p.add_argument("--record-out", default=None, metavar="PATH",
                   help="on exit, write the timing records of the accepted commands here (JSON lines: "
                        "marker, received_ns, applied_ns; time.monotonic_ns)")
    p.add_argument("--temperature-c", action="append", default=[], metavar="JOINT=CELSIUS", type=_joint_value,
                   help="initial winding temperature of one arm joint (MJCF joint name, e.g. "
                        "left_shoulder_pitch_joint=100); repeatable")
    p.add_argument("--motorstate", action="append", default=[], metavar="JOINT=BITS@SECONDS", type=_motorstate_event,
                   help="that motor reports motorstate BITS (decimal or 0x-hex) from SECONDS after start; repeatable")
    p.add_argument("--mode-machine", type=int, default=hg.MODE_MACHINE_29DOF, metavar="N",
                   help="LowState_.mode_machine (4 = 23-DoF, 5 = 29-DoF, 6 = 27-DoF; default 5)")
    p.add_argument("--soc", type=float, default=DEFAULT_SOC_PCT, metavar="PERCENT", help="battery state of charge at start [%%]")
    p.add_argument("--standby-w", type=float, default=0.0, metavar="WATTS",
                   help="power the rest of the robot draws from the battery [W] (default 0: the battery shows the arm alone)")
    p.add_argument("--waist-rad", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("YAW", "ROLL", "PITCH"),
                   help="waist joint angles the robot reports [rad]")
    p.add_argument("--pelvis-rpy-rad", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("ROLL", "PITCH", "YAW"),
                   help="pelvis IMU orientation [rad]")
    p.add_argument("--ambient-c", type=float, default=None, metavar="CELSIUS",
                   help="ambient temperature of the thermal model [degC] (default 25, power.thermal)")
    p.add_argument("--plant", default=None, metavar="FILE",
                   help="plant specification TOML: how the emulated robot differs from the controller's model")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the emulator until SIGINT/SIGTERM (or ``--duration``); print the counters."""
    args = build_parser().parse_args(argv)
    listen = tuple(args.zenoh_listen) if args.zenoh_listen else (DEFAULT_LISTEN_ENDPOINT,)
    try:
        config = EmulatorConfig(link=LinkConfig(mode="peer", listen_endpoints=listen,
                                                connect_endpoints=tuple(args.zenoh_connect)),
                                key_prefix=args.key_prefix, q0_rad=None if args.q0 is None else tuple(args.q0),
                                record_commands=CLI_RECORD_COMMANDS if args.record_out else 0,
                                plant=load_plant(args.plant) if args.plant else None,
                                winding_c=tuple(args.temperature_c), motorstate_events=tuple(args.motorstate),
                                mode_machine=args.mode_machine, soc_pct=args.soc, standby_w=args.standby_w,
                                waist_rad=tuple(args.waist_rad), pelvis_rpy_rad=tuple(args.pelvis_rpy_rad),
                                thermal=None if args.ambient_c is None else ThermalParams(
                                    tuple(float(v) for v in load_power_params().b), ambient_c=args.ambient_c))
        emulator = RobotEmulator(config)
    except (TransportError, BackendError, ValueError, FileNotFoundError) as exc:
        print(f"g1reach sim: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    print(f"g1reach sim: listening on {list(listen)}, connecting to {list(args.zenoh_connect)}, "
          f"key prefix {args.key_prefix!r}", flush=True)
    try:
        final = emulator.run(stop, args.print_every,
                             lambda s: print(json.dumps({**s, "health": emulator.health()}), flush=True))
    except TransportError as exc:
        print(f"g1reach sim: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(final), flush=True)
    if args.record_out:
        with open(args.record_out, "w", encoding="utf-8") as f:
            for r in emulator.command_records():
                f.write(json.dumps({"marker": r.marker, "received_ns": r.received_ns, "applied_ns": r.applied_ns}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
