"""Benchmark of the simulated backends; prints plain numbers.

    write_command_us[median] python_pd <us> mujoco_pd <us> ratio <python_pd / mujoco_pd>
    write_command_us[mean]   ...
    mujoco_real_time_factor <simulated seconds per wall second>  (python_pd <same>)
    write_command_us[random_saturating][median|mean] ...
    kinematic_steps_per_s   <control steps per wall second>

``python_pd`` is the former driver path (the PD law in Python around every ``mj_step``,
``tests/mujoco_pd_reference.PythonPDBackend``), ``mujoco_pd`` the backend's (the law in
MuJoCo's actuators, issue 14); both run the same commands in one process, interleaved
call by call (this 2-core VM is shared: a neighbour's load then slows both alike), and
each figure is the median or the mean per call. ``--nstep`` adds the alternative the
backend did not take (:class:`NStepBackend`: one ``mj_step(m, d, nstep=5)`` per
control period, the last substep's torque, saturation and contacts) to the timing, and
how far its outputs are from the per-substep ones (:func:`compare_nstep`).

MuJoCo: 2000 control steps at dt 0.01 s (5 substeps of 0.002 s each) under a PD command
(kp 50 N m/rad, kd 1.5 N m s/rad, gravity feed-forward) tracking a slow sinusoid around
the centre of the joint ranges. Commands are built before timing, so only the backend's
``write_command`` is timed. Run: ``.venv/bin/python benchmarks/bench_mujoco.py [steps] [--nstep]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from arm import load_arm_model  # noqa: E402
from sim_backend.kinematic import KinematicBackend  # noqa: E402
from sim_backend.mujoco_backend import MujocoBackend  # noqa: E402
from hw_interface import JointCommand, command_arrays  # noqa: E402
from tests.mujoco_pd_reference import PythonPDBackend  # noqa: E402

#: Control steps per run [-] (the brief: 2000 steps = 20 s simulated).
N_STEPS = 2000
#: PD gains of the benchmark command [N m/rad], [N m s/rad] (the tests' moderate PD).
KP_NM_PER_RAD, KD_NM_S_PER_RAD = 50.0, 1.5
#: Amplitude [rad] and frequency [Hz] of the tracked sinusoid (slow: well inside 2.5 rad/s).
AMPLITUDE_RAD, FREQUENCY_HZ = 0.2, 0.5
#: The "random_saturating" workload: a new target every this many control periods [-],
#: kp range [N m/rad], kd range [N m s/rad], feed-forward std [N m], velocity command std
#: [rad/s] (chosen: stiff steps across the joint ranges clip the drivers in ~80 % of the
#: substeps and touch the body in ~30 %).
RANDOM_HOLD_TICKS, RANDOM_KP, RANDOM_KD, RANDOM_FF_STD_NM, RANDOM_DQ_STD_RAD_S = 30, (20.0, 150.0), (0.5, 3.0), 2.0, 0.3


def _commands(arm, n_steps: int, dt_s: float) -> list[JointCommand]:
    t = np.arange(1, n_steps + 1)[:, None] * dt_s
    w = 2 * np.pi * FREQUENCY_HZ
    q = arm.q_centre_rad + AMPLITUDE_RAD * np.sin(w * t)
    dq = np.broadcast_to(AMPLITUDE_RAD * w * np.cos(w * t), q.shape)
    kp, kd = np.full(7, KP_NM_PER_RAD), np.full(7, KD_NM_S_PER_RAD)
    return [JointCommand(q[k], dq[k], kp, kd, arm.gravity_torque(q[k])) for k in range(n_steps)]


def _random_commands(arm, n_steps: int, seed: int = 1) -> list[JointCommand]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_steps):
        if k % RANDOM_HOLD_TICKS == 0:
            q_t = rng.uniform(arm.q_min_rad, arm.q_max_rad)
            kp, kd = rng.uniform(*RANDOM_KP, 7), rng.uniform(*RANDOM_KD, 7)
        out.append(JointCommand(q_t, rng.normal(0, RANDOM_DQ_STD_RAD_S, 7), kp, kd, rng.normal(0, RANDOM_FF_STD_NM, 7)))
    return out


def _time_write_command(cls, arm, commands) -> float:
    """Wall seconds of ``write_command`` over ``commands`` on a fresh ``cls`` backend."""
    backend = cls()
    backend.reset(arm.q_centre_rad)
    t0 = time.perf_counter()
    for cmd in commands:
        backend.write_command(cmd)
    wall_s = time.perf_counter() - t0
    backend.close()
    return wall_s


def bench_write_command(n_steps: int = N_STEPS, workload: str = "tracking",
                        nstep: bool = False) -> dict[str, tuple[float, float]]:
    """(median, mean) microseconds per ``write_command``: ``python_pd`` (reference), ``mujoco_pd``
    (and ``mujoco_pd_nstep``), interleaved call by call on the same commands (each backend
    its own simulation), on the tracking commands or on ``"random_saturating"`` ones
    (contacts in ~30 % of the substeps, where the reference also keeps the former contact count)."""
    arm = load_arm_model()
    if workload == "tracking":
        commands = _commands(arm, n_steps, MujocoBackend().dt_s)
    else:
        commands = _random_commands(arm, n_steps)
    backends = {"python_pd": PythonPDBackend(), "mujoco_pd": MujocoBackend()}
    if nstep:
        backends["mujoco_pd_nstep"] = NStepBackend()
    walls: dict[str, list[float]] = {k: [] for k in backends}
    for backend in backends.values():
        backend.reset(arm.q_centre_rad)
    clock = time.perf_counter
    for cmd in commands:
        for k, backend in backends.items():
            t0 = clock()
            backend.write_command(cmd)
            walls[k].append(clock() - t0)
    for backend in backends.values():
        backend.close()
    return {k: (1e6 * float(np.median(v)), 1e6 * float(np.mean(v))) for k, v in walls.items()}


def bench_mujoco(n_steps: int = N_STEPS) -> float:
    """Simulated seconds per wall second of ``MujocoBackend.write_command``."""
    arm = load_arm_model()
    backend = MujocoBackend()
    commands = _commands(arm, n_steps, backend.dt_s)
    return n_steps * backend.dt_s / _time_write_command(MujocoBackend, arm, commands)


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


# ------------------------------------------------------------ the nstep alternative
class NStepBackend(MujocoBackend):
    """The alternative the backend did not take: the same PD actuators, one
    ``mj_step(m, d, nstep=n_substeps)`` per control period, so only the last substep is
    seen: ``tau_nm`` and ``last_tau_applied_nm`` are its torque, ``last_saturated`` its
    saturation, :attr:`last_touching` whether the arm touched in it (contacts are not counted)."""

    def write_command(self, command) -> None:
        q_t, dq_c, kp, kd, tau_ff = self._delay.push(command_arrays(command))
        if self.plant.kp_scale != 1.0 or self.plant.kd_scale != 1.0:
            kp, kd = kp * self.plant.kp_scale, kd * self.plant.kd_scale
        a, d = self._act_sel, self.data
        self._ctrl[a] = kp * q_t + kd * dq_c + tau_ff
        self._biasprm[a, 1] = self._bias_per_gain * kp
        self._biasprm[a, 2] = self._bias_per_gain * kd
        mujoco.mj_step(self.model, d, nstep=self.n_substeps)
        tau_pd = self._act_force[a] * self._force_to_tau
        self.last_saturated = (tau_pd < self._sat_lo_nm) | (tau_pd > self._sat_hi_nm)
        self.last_touching = bool(d.ncon) and bool(np.any(self._arm_geom[d.contact.geom[:d.ncon]]))
        self._steps += 1
        self.last_tau_applied_nm = self._qfrc[self._dof_sel].copy()
        self._publish(self.last_tau_applied_nm)


def compare_nstep(n_steps: int = N_STEPS) -> None:
    """How far the nstep alternative's torque, saturation and contacts are from the
    backend's per-substep records (same dynamics, so the same states)."""
    arm = load_arm_model()
    workloads = {"tracking": _commands(arm, n_steps, MujocoBackend().dt_s),
                 "random_saturating": _random_commands(arm, n_steps)}
    for name, cmds in workloads.items():
        ref, alt = MujocoBackend(), NStepBackend()
        ref.reset(arm.q_centre_rad)
        alt.reset(arm.q_centre_rad)
        d_tau, d_q, n_sat_alt, n_touch_alt = 0.0, 0.0, 0, 0
        for cmd in cmds:
            ref.write_command(cmd)
            alt.write_command(cmd)
            d_tau = max(d_tau, float(np.max(np.abs(alt.read_state().tau_nm - ref.read_state().tau_nm))))
            d_q = max(d_q, float(np.max(np.abs(alt.true_state()[0] - ref.true_state()[0]))))
            n_sat_alt += bool(alt.last_saturated.any())
            n_touch_alt += alt.last_touching
        n = ref.n_substeps
        print(f"nstep_vs_per_substep[{name}] max_abs_tau_last_minus_mean_nm {d_tau:.3g}  max_abs_q_rad {d_q:.3g}  "
              f"saturated_substeps {ref._sat_substeps} vs {n_sat_alt * n} (last substep x {n})  "
              f"contact_substeps {ref.contact_substeps} vs {n_touch_alt * n}  of {len(cmds) * n}")


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if not a.startswith("--")]
    n_steps = int(args[0]) if args else N_STEPS
    nstep = "--nstep" in argv
    dt_s = MujocoBackend().dt_s
    for workload in ("tracking", "random_saturating"):
        us = bench_write_command(n_steps, workload, nstep)
        tag = "" if workload == "tracking" else f"[{workload}]"
        for i, stat in enumerate(("median", "mean")):
            alt = f" mujoco_pd_nstep {us['mujoco_pd_nstep'][i]:.1f}" if nstep else ""
            old_us, new_us = us["python_pd"][i], us["mujoco_pd"][i]
            print(f"write_command_us{tag}[{stat}] python_pd {old_us:.1f} mujoco_pd {new_us:.1f} "
                  f"ratio {old_us / new_us:.2f}{alt}")
        if workload == "tracking":
            rtf = {k: 1e6 * dt_s / v[1] for k, v in us.items()}
            print(f"mujoco_real_time_factor {rtf['mujoco_pd']:.1f}  (python_pd {rtf['python_pd']:.1f}; from the means)")
    print(f"kinematic_steps_per_s {bench_kinematic(n_steps):.0f}")
    if nstep:
        compare_nstep(n_steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
