"""Benchmark of the simulated backends; prints plain numbers.

    mujoco_real_time_factor <simulated seconds per wall second>
    kinematic_steps_per_s   <control steps per wall second>

MuJoCo: 2000 control steps at dt 0.01 s (5 substeps of 0.002 s each) under a PD command
(kp 50 N m/rad, kd 1.5 N m s/rad, gravity feed-forward) tracking a slow sinusoid around
the centre of the joint ranges. Commands are built before timing, so only the backend's
``write_command`` is timed. Run: ``.venv/bin/python benchmarks/bench_mujoco.py [steps]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import numpy as np  # noqa: E402

from arm import load_arm_model  # noqa: E402
from sim_backend.kinematic import KinematicBackend  # noqa: E402
from sim_backend.mujoco_backend import MujocoBackend  # noqa: E402
from sim_backend.types import JointCommand  # noqa: E402

#: Control steps per run [-] (the brief: 2000 steps = 20 s simulated).
N_STEPS = 2000
#: PD gains of the benchmark command [N m/rad], [N m s/rad] (the tests' moderate PD).
KP_NM_PER_RAD, KD_NM_S_PER_RAD = 50.0, 1.5
#: Amplitude [rad] and frequency [Hz] of the tracked sinusoid (slow: well inside 2.5 rad/s).
AMPLITUDE_RAD, FREQUENCY_HZ = 0.2, 0.5


def _commands(arm, n_steps: int, dt_s: float) -> list[JointCommand]:
    t = np.arange(1, n_steps + 1)[:, None] * dt_s
    w = 2 * np.pi * FREQUENCY_HZ
    q = arm.q_centre_rad + AMPLITUDE_RAD * np.sin(w * t)
    dq = np.broadcast_to(AMPLITUDE_RAD * w * np.cos(w * t), q.shape)
    kp, kd = np.full(7, KP_NM_PER_RAD), np.full(7, KD_NM_S_PER_RAD)
    return [JointCommand(q[k], dq[k], kp, kd, arm.gravity_torque(q[k])) for k in range(n_steps)]


def bench_mujoco(n_steps: int = N_STEPS) -> float:
    """Simulated seconds per wall second of ``MujocoBackend.write_command``."""
    arm = load_arm_model()
    backend = MujocoBackend()
    backend.reset(arm.q_centre_rad)
    commands = _commands(arm, n_steps, backend.dt_s)
    t0 = time.perf_counter()
    for cmd in commands:
        backend.write_command(cmd)
    wall_s = time.perf_counter() - t0
    backend.close()
    return n_steps * backend.dt_s / wall_s


def bench_kinematic(n_steps: int = N_STEPS) -> float:
    """Control steps per wall second of ``KinematicBackend.write_command`` (includes RNEA)."""
    arm = load_arm_model()
    backend = KinematicBackend(arm)
    backend.reset(arm.q_centre_rad)
    commands = _commands(arm, n_steps, backend.dt_s)
    t0 = time.perf_counter()
    for cmd in commands:
        backend.write_command(cmd)
    wall_s = time.perf_counter() - t0
    backend.close()
    return n_steps / wall_s


def main(argv: list[str]) -> int:
    n_steps = int(argv[1]) if len(argv) > 1 else N_STEPS
    print(f"mujoco_real_time_factor {bench_mujoco(n_steps):.1f}")
    print(f"kinematic_steps_per_s {bench_kinematic(n_steps):.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
