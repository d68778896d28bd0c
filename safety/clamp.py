"""Torque clamp by target shaping, the PD command type and the safe-stop command.

The joint drivers (robot and ``sim_backend.MujocoBackend``) evaluate

    tau = kp (q_target - q) + kd (dq_cmd - dq) + tau_ff          (reference README)

themselves, so the safety layer cannot clip tau: it shapes the *targets* so that the
torque predicted at the current state (q, dq) stays within +-limit per joint. The driver
re-evaluates the law at its own rate while the arm moves, so the torque during the period
can still differ from the prediction; the driver's own clip then bounds it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from arm.model import JOINT_NAMES
from safety.events import SafetyConfigError, TorqueLimitTrip

#: Default hold stiffness of the safe stop [N m/rad] (chosen, not tuned on hardware): low,
#: so that holding a slightly wrong q (e.g. after a stale state) does not yank the arm;
#: 0.1 rad of error asks 2 N m, inside every joint's limit (wrist pitch/yaw: 5 N m).
SAFE_STOP_KP_NM_PER_RAD = 20.0
#: Default damping of the safe stop [N m s/rad] (chosen, not tuned on hardware): brakes
#: 1 rad/s with 2 N m; explicit-PD stable for the lightest joint at the MuJoCo timestep
#: (kd dt / I = 2 * 0.002 / ~0.0049 kg m^2 ~ 0.8 < 2; wrist armature 0.00425 kg m^2, MJCF).
SAFE_STOP_KD_NM_S_PER_RAD = 2.0
#: Smallest gain the clamp shapes through [N m/rad for kp, N m s/rad for kd] (chosen):
#: a smaller gain would need a target moved by > (50 N m / 1e-6) = 5e7 rad, or overflow
#: (denormal gains). Such a gain still counts in the predicted torque.
MIN_SHAPING_GAIN = 1e-6


@dataclass(frozen=True)
class PdCommand:
    """A PD driver command as plain arrays, (n,) each. Attribute names match
    ``hw_interface.JointCommand``, so every backend accepts it directly.

    Attributes:
        q_target_rad: position targets [rad].
        dq_cmd_rad_s: velocity commands [rad/s].
        kp_nm_per_rad: position gains [N m/rad].
        kd_nm_s_per_rad: velocity gains [N m s/rad].
        tau_ff_nm: feed-forward torques [N m].
    """

    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nm_s_per_rad: np.ndarray
    tau_ff_nm: np.ndarray


def predicted_pd_torque_nm(q_rad: np.ndarray, dq_rad_s: np.ndarray, q_target_rad: np.ndarray,
                           dq_cmd_rad_s: np.ndarray, kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray,
                           tau_ff_nm: np.ndarray) -> np.ndarray:
    """tau = kp (q_target - q) + kd (dq_cmd - dq) + tau_ff [N m], before any clipping."""
    return kp_nm_per_rad * (q_target_rad - q_rad) + kd_nm_s_per_rad * (dq_cmd_rad_s - dq_rad_s) + tau_ff_nm


class ClampResult(NamedTuple):
    """Output of :func:`shape_pd_target`.

    Attributes:
        q_target_rad: shaped position targets [rad], (n,).
        dq_cmd_rad_s: shaped velocity commands [rad/s], (n,).
        clamped: bool (n,): the joint's predicted torque exceeded its limit.
        unshapeable: bool (n,): clamped with kp and kd both below
            :data:`MIN_SHAPING_GAIN`, so the targets cannot bring the torque (essentially
            tau_ff) within the limit; targets left unchanged there.
    """

    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    clamped: np.ndarray
    unshapeable: np.ndarray


def shape_pd_target(q_rad: np.ndarray, dq_rad_s: np.ndarray, q_target_rad: np.ndarray, dq_cmd_rad_s: np.ndarray,
                    kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray, tau_ff_nm: np.ndarray,
                    torque_limit_nm: np.ndarray) -> ClampResult:
    """Shape (q_target, dq_cmd) so that the predicted PD torque lies in [-limit, +limit].

    Per joint whose predicted torque tau exceeds the limit, with tau* = clip(tau, +-limit):
    - kp >= MIN_SHAPING_GAIN: q_target' = q + (tau* - kd (dq_cmd - dq) - tau_ff) / kp
      (dq_cmd kept);
    - else, kd >= MIN_SHAPING_GAIN: dq_cmd' = dq + (tau* - kp (q_target - q) - tau_ff) / kd
      (q_target kept; with kp = 0 this is dq + (tau* - tau_ff) / kd);
    - else (both gains negligible) the targets are set to the state (q_target' = q,
      dq_cmd' = dq) so the torque is exactly tau_ff; ``unshapeable`` when |tau_ff| itself
      exceeds the limit.
    Joints within the limit are unchanged. Inputs: finite arrays of one shape (n,) (or
    broadcastable batches), gains >= 0; the predicted torque after shaping equals tau* up
    to floating-point rounding. Joint limits on q_target are not enforced here.
    """
    tau = predicted_pd_torque_nm(q_rad, dq_rad_s, q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad,
                                 tau_ff_nm)
    tau_star = np.clip(tau, -torque_limit_nm, torque_limit_nm)
    clamped = np.abs(tau) > torque_limit_nm
    use_kp = clamped & (kp_nm_per_rad >= MIN_SHAPING_GAIN)
    use_kd = clamped & ~use_kp & (kd_nm_s_per_rad >= MIN_SHAPING_GAIN)
    tiny = clamped & ~use_kp & ~use_kd
    unshapeable = tiny & (np.abs(tau_ff_nm) > torque_limit_nm)
    neutral = tiny & ~unshapeable
    kp_safe = np.where(use_kp, kp_nm_per_rad, 1.0)
    kd_safe = np.where(use_kd, kd_nm_s_per_rad, 1.0)
    q_new = q_rad + (tau_star - kd_nm_s_per_rad * (dq_cmd_rad_s - dq_rad_s) - tau_ff_nm) / kp_safe
    dq_new = dq_rad_s + (tau_star - kp_nm_per_rad * (q_target_rad - q_rad) - tau_ff_nm) / kd_safe
    q_out = np.where(use_kp, q_new, np.where(neutral, q_rad, q_target_rad))
    dq_out = np.where(use_kd, dq_new, np.where(neutral, dq_rad_s, dq_cmd_rad_s))
    return ClampResult(q_out, dq_out, clamped, unshapeable)


class TorqueClamp:
    """Keeps the predicted PD torque within +-``torque_limit_nm`` by shaping the targets.

    Args:
        torque_limit_nm: per-joint limit [N m], (n,), > 0 (e.g. ``ArmModel.torque_limit_nm``:
            25 N m on the first five joints, 5 N m on wrist pitch/yaw, reference README).
        joint_names: names reported in trips; default ``arm.JOINT_NAMES``.
    """

    def __init__(self, torque_limit_nm: np.ndarray, joint_names: tuple[str, ...] = JOINT_NAMES) -> None:
        limit = np.asarray(torque_limit_nm, float)
        if limit.shape != (len(joint_names),) or not (np.all(np.isfinite(limit)) and np.all(limit > 0)):
            raise SafetyConfigError("torque_limit_nm", torque_limit_nm,
                                    f"need {len(joint_names)} finite limits > 0 N m")
        self.torque_limit_nm = limit
        self.joint_names = tuple(joint_names)

    def shape(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, q_target_rad: np.ndarray, dq_cmd_rad_s: np.ndarray,
              kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray, tau_ff_nm: np.ndarray) -> ClampResult:
        """:func:`shape_pd_target` with this clamp's limits (see there)."""
        return shape_pd_target(q_rad, dq_rad_s, q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad,
                               tau_ff_nm, self.torque_limit_nm)

    def within(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, q_target_rad: np.ndarray, dq_cmd_rad_s: np.ndarray,
               kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray, tau_ff_nm: np.ndarray) -> bool:
        """The predicted PD torque is within +-limit on every joint, i.e. :meth:`shape`
        would change nothing (the tick's fast path; (n,) arrays as there)."""
        tau = predicted_pd_torque_nm(q_rad, dq_rad_s, q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad,
                                     tau_ff_nm)
        return bool((np.abs(tau) <= self.torque_limit_nm).all())

    def trip_for(self, result: ClampResult, tau_ff_nm: np.ndarray) -> TorqueLimitTrip | None:
        """The trip for the first unshapeable joint of ``result``; ``value`` is its
        feed-forward tau_ff [N m], which then sets the torque."""
        bad = np.flatnonzero(result.unshapeable)
        if not bad.size:
            return None
        i = int(bad[0])
        return TorqueLimitTrip(i, self.joint_names[i], tau_ff_nm[i], self.torque_limit_nm[i])


def safe_stop_command(q_rad: np.ndarray, dq_rad_s: np.ndarray,
                      kp_nm_per_rad: float | np.ndarray = SAFE_STOP_KP_NM_PER_RAD,
                      kd_nm_s_per_rad: float | np.ndarray = SAFE_STOP_KD_NM_S_PER_RAD,
                      tau_ff_nm: np.ndarray | None = None) -> PdCommand:
    """Hold the current position with damping: q_target = q, dq_cmd = 0.

    The driver torque is then kp (q - q_meas) - kd dq + tau_ff, i.e. pure damping at the
    moment of the stop. Send it unclamped: the driver's own torque clip bounds it, and
    shaping would give up braking.

    A joint whose q is not finite (the trip may be ``non_finite`` on q itself) gets
    q_target = 0 and kp = 0 there: damping only. Non-finite feed-forward entries become 0.

    Args:
        q_rad: current joint positions [rad], (n,).
        dq_rad_s: current joint velocities [rad/s], (n,) (used only for its shape; the
            hold law damps whatever velocity the driver measures).
        kp_nm_per_rad: hold stiffness [N m/rad], scalar or (n,); default
            :data:`SAFE_STOP_KP_NM_PER_RAD`.
        kd_nm_s_per_rad: damping [N m s/rad], scalar or (n,); default
            :data:`SAFE_STOP_KD_NM_S_PER_RAD`.
        tau_ff_nm: feed-forward [N m], (n,), e.g. ``ArmModel.gravity_torque(q)``; default 0.
    """
    q = np.array(q_rad, dtype=float)
    if q.ndim != 1:
        raise SafetyConfigError("q_rad", q.shape, "need shape (n,)")
    n = q.shape[0]
    if np.asarray(dq_rad_s).shape != q.shape:
        raise SafetyConfigError("dq_rad_s", np.asarray(dq_rad_s).shape, f"need shape {q.shape}")
    kp = np.broadcast_to(np.asarray(kp_nm_per_rad, float), (n,)).copy()
    kd = np.broadcast_to(np.asarray(kd_nm_s_per_rad, float), (n,)).copy()
    if not (np.all(np.isfinite(kp)) and np.all(kp >= 0) and np.all(np.isfinite(kd)) and np.all(kd >= 0)):
        raise SafetyConfigError("kp_nm_per_rad/kd_nm_s_per_rad", (kp_nm_per_rad, kd_nm_s_per_rad),
                                "need finite gains >= 0")
    ff = np.zeros(n) if tau_ff_nm is None else np.array(tau_ff_nm, dtype=float)
    if ff.shape != q.shape:
        raise SafetyConfigError("tau_ff_nm", ff.shape, f"need shape {q.shape}")
    unknown = ~np.isfinite(q)
    q[unknown], kp[unknown] = 0.0, 0.0
    ff[~np.isfinite(ff)] = 0.0
    return PdCommand(q, np.zeros(n), kp, kd, ff)
