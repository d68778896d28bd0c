"""Evaluation through the real control loop on a dynamics backend (paper sec:mujoco_validation).

Every episode runs :class:`policy_runtime.loop.ControlLoop` (the same loop and safety
pipeline as the service) on a lock-step backend with a simulated clock, from the
target's initial state, and is scored with the same metrics as the kinematic evaluation
plus actuator saturation (fraction of MuJoCo substeps with a clipped torque) and the
torque-clamp fraction.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import JOINT_NAMES, ArmModel, load_arm_model
from arm.ik import IKOptions, solve_ik
from policy_runtime.controllers import MinJerkController, PolicyController, ReachTarget
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from safety.pipeline import FaultLatch, SafetyPipeline
from training.evaluation import _stats
from training.targets import TargetSet, sample_envelope_targets, sample_target_set


def make_targets(arm: ArmModel, kind: str, episodes: int, seed: int) -> tuple[TargetSet, np.ndarray | None]:
    if kind == "joint":
        return sample_target_set(arm, episodes, seed), None
    if kind == "envelope":
        return sample_envelope_targets(arm, episodes, seed)
    raise ValueError(f"unknown target distribution {kind!r}; choose joint or envelope")


def make_backend(name: str):
    if name == "mujoco":
        from sim_backend.mujoco_backend import MujocoBackend

        return MujocoBackend()
    if name == "kinematic":
        from sim_backend.kinematic import KinematicBackend

        return KinematicBackend()
    raise ValueError(f"unknown backend {name!r}")


def run_loop_episodes(controller_name: str, targets: TargetSet, backend_name: str = "mujoco",
                      policy_path: str | Path | None = None, kp: float = 50.0, kd: float = 1.5,
                      arm: ArmModel | None = None, progress: bool = True, oracle_goal: bool = True,
                      gravity_feedforward: bool = False) -> dict:
    """One loop trial per target; returns the metrics dict.

    ``oracle_goal``: for joint-space targets, min-jerk aims at the sampled q* (the paper's
    oracle); the policy always gets the admission IK solution, as in the service.
    """
    arm = arm or load_arm_model()
    backend = make_backend(backend_name)
    loop = ControlLoop(backend, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm),
                       LoopConfig(kp_nm_per_rad=kp, kd_nm_s_per_rad=kd, gravity_feedforward=gravity_feedforward),
                       SimulatedClock())
    if controller_name == "policy":
        from policy_runtime.actor import load_actor

        actor = load_actor(policy_path, arm)
        controller = PolicyController(actor)
    elif controller_name == "minjerk":
        actor = None
        controller = MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s)
    else:
        raise ValueError(f"unknown controller {controller_name!r}")
    n = len(targets)
    rows = []
    sat = []
    for i in tqdm(range(n), desc=f"{backend_name} {controller_name}", disable=not progress, leave=False):
        backend.reset(targets.q_init_rad[i])
        if controller_name == "minjerk" and oracle_goal:
            q_goal = targets.q_goal_rad[i]
        else:
            q_goal = solve_ik(arm, targets.p_target_m[i], targets.R_target[i], q_init_rad=targets.q_init_rad[i],
                              seed=i, options=IKOptions()).q_rad
        o = loop.run_trial(controller, ReachTarget(targets.p_target_m[i], targets.R_target[i], q_goal))
        if loop.latch.active:
            loop.latch.reset()
        rows.append(o)
        sat.append(float(getattr(backend, "saturation_fraction", float("nan"))))
    backend.close()
    succ = np.array([o.success for o in rows])
    energy = np.array([o.energy_j for o in rows])
    steps = np.array([max(o.ticks, 1) for o in rows])
    dt = loop.config.dt_s
    msj = []
    for o in rows:
        dq = o.trace.get("dq")
        if dq is not None and len(dq) >= 3:
            jerk = np.diff(dq, 2, axis=0) / dt**2
            msj.append(float(np.mean(jerk**2)))
    terms = {k: float(np.mean([o.energy_terms_j[k] for o in rows])) for k in rows[0].energy_terms_j}
    total = sum(terms.values())
    metrics = {
        "controller": controller_name, "backend": backend_name, "episodes": n, "kp": kp, "kd": kd,
        "gravity_feedforward": gravity_feedforward,
        "success_rate": float(succ.mean()),
        "energy_j": _stats(energy), "energy_success_j": _stats(energy[succ]),
        "duration_s": _stats(steps * dt), "steps": _stats(steps),
        "final_position_error_m": _stats([o.final_position_error_m for o in rows]),
        "final_orientation_error_rad": _stats([o.final_orientation_error_rad for o in rows]),
        "msj_rad2_s6": float(np.mean(msj)) if msj else None,
        "saturation_fraction": float(np.mean([o.action_saturation_fraction for o in rows])),
        "actuator_saturation_fraction": float(np.nanmean(sat)) if np.any(np.isfinite(sat)) else None,
        "clamp_fraction": float(np.mean([o.clamp_fraction for o in rows])),
        "energy_terms_j": terms,
        "energy_terms_share_pct": {k: (100.0 * v / total if total else 0.0) for k, v in terms.items()},
        "reasons": {r: int(sum(o.reason == r for o in rows)) for r in sorted({o.reason for o in rows})},
        "lateness_p99_s": float(np.max([o.lateness_s["p99"] or 0 for o in rows])),
        "per_joint": {
            "joint": list(JOINT_NAMES),
            "dq_abs_mean_rad_s": np.mean([np.abs(o.trace["dq"]).mean(axis=0) for o in rows if len(o.trace["dq"])], axis=0).tolist(),
            "dq_abs_max_rad_s": np.max([o.peak_velocity_rad_s for o in rows], axis=0).tolist(),
            "saturation_pct": [float("nan")] * 7,
            "tau_abs_mean_nm": np.mean([np.abs(o.trace["tau"]).mean(axis=0) for o in rows if len(o.trace["tau"])], axis=0).tolist(),
            "tau_abs_max_nm": np.max([o.peak_torque_nm for o in rows], axis=0).tolist(),
            "energy_mean_j": np.mean([o.energy_per_joint_j for o in rows], axis=0).tolist(),
        },
    }
    if actor is not None:
        metrics["policy"] = {"path": str(actor.path), "sha256": actor.sha256, "name": actor.name}
    return metrics


def evaluate_dynamics(controller_name: str, episodes: int, seed: int, policy_path: str | Path | None = None,
                      targets_kind: str = "joint", kp: float = 50.0, kd: float = 1.5, backend: str = "mujoco",
                      progress: bool = True, gravity_feedforward: bool = False) -> dict:
    """``g1reach eval --backend mujoco``: targets from ``seed``, PD gains kp [N m/rad], kd [N m s/rad]."""
    arm = load_arm_model()
    targets, ik_res = make_targets(arm, targets_kind, episodes, seed)
    m = run_loop_episodes(controller_name, targets, backend, policy_path, kp, kd, arm, progress,
                          gravity_feedforward=gravity_feedforward)
    m.update(seed=seed, targets=targets_kind)
    if ik_res is not None:
        m["ik_residual_m"] = _stats(ik_res)
    return m
