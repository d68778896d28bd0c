"""Micro-benchmark of robot_link.hg_codec: microseconds per message.

Run: ``.venv/bin/python benchmarks/bench_codec.py [--number N] [--repeat R]``.
Prints one ``name microseconds`` line per operation (best of R repeats of N calls).
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from robot_link import hg_codec as h  # noqa: E402


def _messages() -> tuple[h.LowCmd, h.LowState]:
    rng = np.random.default_rng(0)
    cmd = h.left_arm_command(
        rng.normal(size=7), rng.normal(size=7), rng.normal(size=7),
        np.full(7, 40.0), np.full(7, 1.0), motor_mode=1, arm_sdk_weight=1.0,
    )
    state = h.LowState(tick_ms=123456, q_rad=rng.normal(size=h.NUM_MOTORS),
                       dq_rad_s=rng.normal(size=h.NUM_MOTORS), tau_est_nm=rng.normal(size=h.NUM_MOTORS))
    return cmd, state


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--number", type=int, default=5000, help="calls per repeat")
    parser.add_argument("--repeat", type=int, default=5, help="repeats (best is reported)")
    args = parser.parse_args(argv)

    cmd, state = _messages()
    state_payload = h.encode_low_state(state)
    cmd_payload = h.encode_low_cmd(cmd)
    cases = {
        "decode_arm_state_us": lambda: h.decode_arm_state(state_payload),
        "decode_low_state_us": lambda: h.decode_low_state(state_payload),
        "encode_low_cmd_with_crc_us": lambda: h.encode_low_cmd(cmd),
        "crc_only_us": lambda: h.compute_low_cmd_crc(cmd),
        "decode_low_cmd_with_crc_us": lambda: h.decode_low_cmd(cmd_payload),
        "encode_low_state_us": lambda: h.encode_low_state(state),
    }
    for name, fn in cases.items():
        best_s = min(timeit.repeat(fn, number=args.number, repeat=args.repeat)) / args.number
        print(f"{name} {best_s * 1e6:.2f}")
    return 0


if __name__ == "__main__":
    # No SystemExit: benchmarks/run_all.py runs this file with runpy and goes on after it.
    main(sys.argv[1:] if Path(sys.argv[0]).name == Path(__file__).name else [])
