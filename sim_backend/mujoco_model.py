"""What the MuJoCo backend needs of an MJCF's arm, and reads from it: the control period
as a whole number of physics substeps, the per-joint torque interval MuJoCo can apply,
and the check that the joint drivers' PD law can move into MuJoCo's actuators
(:meth:`sim_backend.mujoco_backend.MujocoBackend._configure_drivers`)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from hw_interface import BackendError, ControlPeriodError

#: Relative tolerance on dt_s / timestep being an integer [-] (float rounding of 0.01/0.002).
_SUBSTEP_RTOL = 1e-9


class MujocoModelError(BackendError):
    """The MJCF cannot drive the seven arm joints (missing joint or actuator, unsupported
    transmission, unlimited torque).

    Attributes:
        path: model file.
        reason: what is wrong.
    """

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")


def substeps_per_period(dt_s: float, timestep_s: float) -> int:
    """n with dt_s = n * timestep_s (n >= 1), else :class:`ControlPeriodError`."""
    if not (np.isfinite(dt_s) and np.isfinite(timestep_s) and dt_s > 0 and timestep_s > 0):
        raise ControlPeriodError(dt_s, timestep_s)
    ratio = dt_s / timestep_s
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > _SUBSTEP_RTOL * ratio:
        raise ControlPeriodError(dt_s, timestep_s)
    return n


def _interval(a: float, b: float) -> tuple[float, float]:
    return (min(a, b), max(a, b))


def torque_interval(model: mujoco.MjModel, actuator_ids: np.ndarray, joint_ids: np.ndarray,
                     path: str | Path, ctrl_clamped: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, gear) per arm joint as :func:`joint_torque_limits_nm`, without the
    finiteness check; ``ctrl_clamped=False`` leaves ctrlrange out (what MuJoCo itself
    applies under ``mjDSBL_CLAMPCTRL``)."""
    lo = np.full(len(actuator_ids), -np.inf)
    hi = np.full(len(actuator_ids), np.inf)
    gear = model.actuator_gear[actuator_ids, 0].astype(float)
    for k, (a, j) in enumerate(zip(actuator_ids, joint_ids)):
        if gear[k] == 0.0:
            raise MujocoModelError(path, f"actuator {a} has zero gear")
        intervals = []
        if model.actuator_ctrllimited[a] and ctrl_clamped:
            intervals.append(_interval(*(model.actuator_ctrlrange[a] * gear[k])))
        if model.actuator_forcelimited[a]:
            intervals.append(_interval(*(model.actuator_forcerange[a] * gear[k])))
        if model.jnt_actfrclimited[j]:
            intervals.append(tuple(model.jnt_actfrcrange[j]))
        for a_lo, a_hi in intervals:
            lo[k], hi[k] = max(lo[k], a_lo), min(hi[k], a_hi)
    return lo, hi, gear


def joint_torque_limits_nm(model: mujoco.MjModel, actuator_ids: np.ndarray, joint_ids: np.ndarray,
                           path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per arm joint: (tau_min_nm, tau_max_nm, gear) of its actuator, as compiled.

    The joint-torque interval is the intersection of ctrlrange x gear (when
    ``ctrllimited``), forcerange x gear (when ``forcelimited``) and the joint's
    ``actuatorfrcrange`` (when ``actfrclimited``): the torque MuJoCo can actually apply.
    Read it before ``MujocoBackend._configure_drivers`` rewrites the actuators.
    """
    lo, hi, gear = torque_interval(model, actuator_ids, joint_ids, path)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise MujocoModelError(path, f"actuator torque limits must be finite and non-empty, got {lo} .. {hi}")
    return lo, hi, gear


def index_or_slice(ids: np.ndarray) -> np.ndarray | slice:
    """``ids`` as a slice when they are consecutive (a view, not a fancy-index copy)."""
    if ids.size and np.array_equal(ids, np.arange(ids[0], ids[0] + ids.size)):
        return slice(int(ids[0]), int(ids[0]) + ids.size)
    return ids


def require_pd_model(model: mujoco.MjModel, actuator_ids: np.ndarray, path: str | Path) -> None:
    """:class:`MujocoModelError` unless the driver law can move into MuJoCo's actuators
    with the same dynamics: the arm's actuators are motors (no activation, fixed gain 1,
    no bias) and the integrator is Euler, or implicitfast with nothing velocity-dependent
    that implicitfast treats implicitly and Euler would not (tendon damping, fluid forces,
    flexes, free joints, other actuators' velocity terms)."""
    m = model
    for a in actuator_ids:
        if (m.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE or m.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                or m.actuator_gainprm[a, 0] != 1.0 or m.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE):
            raise MujocoModelError(path, f"actuator {a} is not a motor (the PD driver law needs one)")
    integrator = m.opt.integrator
    if integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return
    if integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        raise MujocoModelError(path, f"integrator {mujoco.mjtIntegrator(integrator).name}: the PD driver law "
                                     "runs in MuJoCo's actuators and needs Euler or implicitfast")
    others = np.setdiff1d(np.arange(m.nu), actuator_ids)
    others_affine = bool(np.any(m.actuator_gaintype[others] != mujoco.mjtGain.mjGAIN_FIXED)
                         or np.any(m.actuator_biastype[others] != mujoco.mjtBias.mjBIAS_NONE))
    velocity_terms = [
        ("tendon damping", m.ntendon > 0 and bool(np.any(m.tendon_damping != 0))),
        ("fluid forces", m.opt.density > 0 or m.opt.viscosity > 0),
        ("flexes", m.nflex > 0),
        ("a free joint", bool(np.any(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE))),
        ("other non-motor actuators", others_affine),
    ]
    for what, present in velocity_terms:
        if present:
            raise MujocoModelError(path, f"implicitfast with {what}: Euler would integrate it differently, "
                                         "so the PD driver law cannot move into MuJoCo's actuators")
