"""Action -> joint command mapping (paper eq:q_target, eq:dq_desired, eq:dq_cmd).

Action modes (an actor's card names the one it was trained with):

``incremental`` (the paper): a in [-1, 1]^7 displaces the position target,
    q_tgt = clip(q + a * Dq_max, q_min, q_max); dq_des = k_p (q_tgt - q) - k_d dq;
    dq_cmd = clip(dq_des, -dq_max, dq_max).
``residual_attractor``: a = clip(a_base + s * a_policy, -1, 1), then ``incremental``.
    a_base is a critically damped joint-space attractor to the admission IK solution
    q_ik: the next velocity dq + dt (w^2 (q_ik - q) - 2 w dq), over dq_max.
    (Measured: an additive residual has the authority to move the attractor's
    equilibrium by s dq_max / (dt w^2) = 0.5 rad for s = 0.05, and SAC's early actor
    updates used it to destroy success; kept for the ablation.)
``attractor_gain``: the policy sets each joint's attractor frequency,
    w_i = w0 exp(s a_i) (s = ln 2: w in [w0/2, 2 w0]), then ``incremental`` with the
    attractor's next velocity. Every action converges to q_ik; the policy shapes speed,
    timing and energy, not the goal. On a real (tracking) robot the attractor integrates
    its own reference state (:func:`attractor_reference_step`) and the drivers track it;
    under the kinematic perfect tracker the reference *is* the measured state, so
    training and deployment run the same function. (Feeding the measured velocity back
    through q_tgt = q + a Dq_max instead gives the PD a torque k_p/15 dq along the motion:
    negative damping, measured unstable in MuJoCo at k_p = 50.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _clip(x: np.ndarray, lo, hi) -> np.ndarray:
    """``np.clip(x, lo, hi)`` (lo <= hi) as two ufunc calls: the same values, without
    ``np.clip``'s Python dispatch (3 us a call on the 100 Hz tick, measured)."""
    return np.minimum(np.maximum(x, lo), hi)


ACTION_MODES = ("incremental", "residual_attractor", "attractor_gain")


@dataclass(frozen=True)
class ActionSpec:
    """Attributes:
    mode: one of :data:`ACTION_MODES`.
    q_min_rad, q_max_rad: joint limits [rad], (7,).
    dq_max_rad_s: speed limit [rad/s].
    kp_per_s: k_p [1/s]; kd: k_d [-].
    dt_s: control period [s] (used by the attractor).
    attractor_omega_rad_s: natural frequency w of the attractor [rad/s].
    residual_scale: s, the policy's share of the action [-].
    """

    mode: str
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    dq_max_rad_s: float
    kp_per_s: float
    kd: float
    dt_s: float
    attractor_omega_rad_s: float = 5.0
    residual_scale: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in ACTION_MODES:
            raise ValueError(f"unknown action mode {self.mode!r}; known: {ACTION_MODES}")

    @property
    def dq_step_max_rad(self) -> float:
        """Delta q_max = dq_max / k_p [rad]."""
        return self.dq_max_rad_s / self.kp_per_s

    def to_card(self) -> dict:
        d = {
            "mode": self.mode,
            "dq_step_max_rad": self.dq_step_max_rad,
            "kp_per_s": self.kp_per_s,
            "kd": self.kd,
            "dq_max_rad_s": self.dq_max_rad_s,
            "dt_s": self.dt_s,
        }
        if self.mode in ("residual_attractor", "attractor_gain"):
            d.update(attractor_omega_rad_s=self.attractor_omega_rad_s, residual_scale=self.residual_scale)
        return d


def attractor_action(spec: ActionSpec, q_rad: np.ndarray, dq_rad_s: np.ndarray, q_goal_rad: np.ndarray,
                     omega_rad_s: np.ndarray | float | None = None) -> np.ndarray:
    """Critically damped step towards q_goal with frequency w [rad/s] (default the spec's), in [-1, 1]."""
    w = spec.attractor_omega_rad_s if omega_rad_s is None else omega_rad_s
    dq_next = dq_rad_s + spec.dt_s * (w * w * (q_goal_rad - q_rad) - 2.0 * w * dq_rad_s)
    return _clip(dq_next / spec.dq_max_rad_s, -1.0, 1.0)


def effective_action(
    spec: ActionSpec, a_policy: np.ndarray, q_rad: np.ndarray, dq_rad_s: np.ndarray, q_goal_rad: np.ndarray | None = None
) -> np.ndarray:
    """The action in [-1, 1]^7 that enters eq:q_target, for the spec's mode."""
    a = _clip(np.asarray(a_policy, dtype=float), -1.0, 1.0)
    if spec.mode == "incremental":
        return a
    if q_goal_rad is None:
        raise ValueError(f"{spec.mode} needs the IK goal q_goal_rad")
    if spec.mode == "attractor_gain":
        omega = spec.attractor_omega_rad_s * np.exp(spec.residual_scale * a)
        return attractor_action(spec, q_rad, dq_rad_s, q_goal_rad, omega)
    return _clip(attractor_action(spec, q_rad, dq_rad_s, q_goal_rad) + spec.residual_scale * a, -1.0, 1.0)


def action_to_command(spec: ActionSpec, a: np.ndarray, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eq:q_target, eq:dq_desired, eq:dq_cmd.

    Args:
        a: effective action in [-1, 1], (..., 7).
        q_rad, dq_rad_s: current joint state [rad], [rad/s].
    Returns:
        (q_target_rad, dq_cmd_rad_s).
    """
    q_tgt = _clip(q_rad + a * spec.dq_step_max_rad, spec.q_min_rad, spec.q_max_rad)
    dq_des = spec.kp_per_s * (q_tgt - q_rad) - spec.kd * dq_rad_s
    dq_cmd = _clip(dq_des, -spec.dq_max_rad_s, spec.dq_max_rad_s)
    return q_tgt, dq_cmd


def attractor_reference_step(spec: ActionSpec, q_ref_rad: np.ndarray, dq_ref_rad_s: np.ndarray,
                             q_goal_rad: np.ndarray, a_policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of the ``attractor_gain`` reference: (q_ref, dq_ref) -> next (q_ref, dq_ref).

    dq_next = clip(dq + dt (w^2 (q_goal - q) - 2 w dq), +-dq_max), w = w0 exp(s a);
    q_next = clip(q + dq_next dt, q_min, q_max); dq_next is then the realised (q_next - q)/dt.
    """
    a = effective_action(spec, a_policy, q_ref_rad, dq_ref_rad_s, q_goal_rad)
    _, dq_cmd = action_to_command(spec, a, q_ref_rad, dq_ref_rad_s)
    q_next = _clip(q_ref_rad + dq_cmd * spec.dt_s, spec.q_min_rad, spec.q_max_rad)
    return q_next, (q_next - q_ref_rad) / spec.dt_s
