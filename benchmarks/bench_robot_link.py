"""End-to-end command latency on loopback: ``ZenohRobotBackend.write_command`` -> emulator.

Run: ``.venv/bin/python benchmarks/bench_robot_link.py [--count N] [--period-ms P]``.

Method: the robot emulator (``sim_backend.robot_emulator``) runs as a separate process,
listening on a free loopback port, with ``--record-out``: for every accepted command it
records ``LowCmd_.reserve[0]`` with the time its subscriber callback had decoded and
CRC-checked it (*receive*) and the start of the first 2 ms physics step that used it
(*apply*). The backend (``stamp_command_seq``) writes its command sequence number into
``reserve[0]``; this script records ``time.monotonic_ns()`` just before each
``write_command`` at ``--period-ms`` (100 Hz like the loop, absolute deadlines). Both
processes read CLOCK_MONOTONIC, so the differences are one-way latencies. Apply latency
includes the wait for the next step boundary (uniform in 0..2 ms on its own); a command
superseded before any step used it (two arrived within one step, after a stall) has no
apply time and is counted as ``replaced_unapplied`` instead.

Prints one ``name value`` line per number (milliseconds, or a count).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from robot_link.link_config import RobotLinkConfig  # noqa: E402
from robot_link.robot_backend import ZenohRobotBackend  # noqa: E402


#: Gap in the state stream tolerated by the benchmark's backend [s] (see main).
BENCH_OUTAGE_S = 10.0


class _Cmd:
    """A hold command (the five arrays the backend reads)."""

    def __init__(self, q_rad: np.ndarray) -> None:
        self.q_target_rad = q_rad
        self.dq_cmd_rad_s = np.zeros(7)
        self.kp_nm_per_rad = np.full(7, 50.0)
        self.kd_nm_s_per_rad = np.full(7, 1.5)
        self.tau_ff_nm = np.zeros(7)


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values_ms: np.ndarray, name: str) -> None:
    for q in (50, 99):
        print(f"{name}_p{q}_ms {np.percentile(values_ms, q):.3f}")
    print(f"{name}_max_ms {values_ms.max():.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=500, help="commands to time")
    parser.add_argument("--period-ms", type=float, default=10.0, help="command period [ms]")
    args = parser.parse_args(argv)

    endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        record_path = Path(tmp) / "records.jsonl"
        emulator = subprocess.Popen(
            [sys.executable, "-m", "sim_backend.emulator_cli", "--zenoh-listen", endpoint,
             "--record-out", str(record_path)],
            cwd=ROOT, stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            # A peer opens at once and retries the connect until the emulator listens.
            # outage_s is raised: a scheduling stall on a loaded machine must not drop the
            # arm_sdk weight mid-measurement (the stalls show in the percentiles instead).
            backend = ZenohRobotBackend(RobotLinkConfig(mode="peer", connect_endpoints=(endpoint,),
                                                        stamp_command_seq=True, outage_s=BENCH_OUTAGE_S))
            try:
                backend.wait_for_state(30.0)
                backend.ramp_in(0.1)
                cmd = _Cmd(backend.read_state().q_rad.copy())
                sent_ns: dict[int, int] = {}
                write_s = []
                period_s = args.period_ms * 1e-3
                t0 = time.monotonic()
                for k in range(args.count):
                    remaining = t0 + k * period_s - time.monotonic()
                    if remaining > 0:
                        time.sleep(remaining)
                    t_ns = time.monotonic_ns()
                    backend.write_command(cmd)
                    write_s.append((time.monotonic_ns() - t_ns) * 1e-9)
                    sent_ns[backend.stats()["commands_sent"]] = t_ns
                time.sleep(0.05)
                outages = backend.stats()["outages"]
            finally:
                backend.close()
        finally:
            emulator.send_signal(signal.SIGINT)
            emulator.wait(30.0)
        records = [json.loads(line) for line in record_path.read_text().splitlines()]

    by_marker = {r["marker"]: r for r in records}
    recv = np.array([(by_marker[m]["received_ns"] - t) * 1e-6 for m, t in sent_ns.items() if m in by_marker])
    apply = np.array([(by_marker[m]["applied_ns"] - t) * 1e-6 for m, t in sent_ns.items()
                      if m in by_marker and by_marker[m]["applied_ns"]])
    print(f"robot_link_commands_sent {len(sent_ns)}")
    print(f"robot_link_commands_lost {len(sent_ns) - len(recv)}")
    print(f"robot_link_commands_replaced_unapplied {len(recv) - len(apply)}")
    print(f"robot_link_state_outages {outages}")
    _pct(np.array(write_s) * 1e3, "robot_link_write_command_call")
    if recv.size:
        _pct(recv, "robot_link_write_to_receive")
    if apply.size:
        _pct(apply, "robot_link_write_to_apply")
    return 0


if __name__ == "__main__":
    # No SystemExit: benchmarks/run_all.py runs this file with runpy and goes on after it.
    main(sys.argv[1:] if Path(sys.argv[0]).name == Path(__file__).name else [])
