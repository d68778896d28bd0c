"""The 7-DOF arm's self-motion: the postures that put the hand at one 6-D pose.

With seven joints and a six-dimensional pose task the arm has a one-parameter family of
postures for a pose away from singularities (its self-motion manifold; the "elbow swivel").
:func:`self_motion_postures` walks it both ways from a solution: a step of ``step_rad``
(joint-space norm) along the Jacobian's null vector, projected back onto the pose by
Gauss-Newton iterations, until a posture fails ``accept`` (joint limits, the body), the
projection fails (a singularity, where the family ends or turns) or ``max_travel_rad`` is
covered. Parameterised by the signed joint-space path length ``s`` [rad] from the start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from arm.kinematics import orientation_error
from arm.model import ArmModel


class SelfMotionInputError(ValueError):
    """A self-motion walk's settings are out of range. Attributes: field, value."""

    def __init__(self, field: str, value) -> None:
        self.field, self.value = field, value
        super().__init__(f"self-motion {field} = {value!r} is out of range")


@dataclass(frozen=True)
class SelfMotionOptions:
    """Attributes:
        step_rad: joint-space step along the manifold [rad] (chosen: 0.1, 1/20 of the travel,
            twice the lever's 0.05: the goal posture's choice scores every posture of the walk,
            ~1 ms each; walk and scoring together took p95 0.079 s on the lever's 60 reaches,
            ``results/energy_service/goal_posture_lever_n60_v2.json``, this 2-core VM under load).
        max_travel_rad: the longest walk each way [rad] (chosen: 2.0; the lever's best
            postures lay within 2.0 of the IK's, ``results/energy_service/goal_posture_lever_n60.json``).
        project_tol_m, project_tol_rad: the projection's residuals [m], [rad] (0.2 mm and
            2 mrad: 5x tighter than admission's IK tolerance, 1 mm / 0.01 rad, so a posture of
            the walk meets the pose at least as well as the IK's own).
        project_iterations: Gauss-Newton iterations per projection [-] (a step of 0.1 rad
            leaves ~1 cm of pose error, which 2-3 iterations remove; 20 is a cap).
        damping: the projection's damping [m] (1e-3: well-conditioned away from singularities).
    """

    step_rad: float = 0.1
    max_travel_rad: float = 2.0
    project_tol_m: float = 2e-4
    project_tol_rad: float = 2e-3
    project_iterations: int = 20
    damping: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("step_rad", "max_travel_rad", "project_tol_m", "project_tol_rad", "damping"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise SelfMotionInputError(name, v)
        if self.project_iterations < 1:
            raise SelfMotionInputError("project_iterations", self.project_iterations)


def project_to_pose(arm: ArmModel, q_rad: np.ndarray, p_target_m: np.ndarray, R_target: np.ndarray,
                    options: SelfMotionOptions = SelfMotionOptions()) -> tuple[np.ndarray, bool]:
    """Gauss-Newton from ``q_rad`` [rad] onto the pose (p [m] in the pelvis frame, R pelvis <- EE):
    (q [rad], whether both residuals are within the options' tolerances)."""
    q = np.asarray(q_rad, float).copy()
    lam2 = options.damping ** 2
    for _ in range(options.project_iterations + 1):
        p, R = arm.fk(q)
        e = np.concatenate([p_target_m - p, orientation_error(R_target, R)])
        if np.linalg.norm(e[:3]) < options.project_tol_m and np.linalg.norm(e[3:]) < options.project_tol_rad:
            return q, True
        J = arm.jacobian(q)
        q = q + J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
    return q, False


def self_motion_postures(arm: ArmModel, q_rad: np.ndarray, p_target_m: np.ndarray, R_target: np.ndarray,
                         accept: Callable[[np.ndarray], bool] | None = None,
                         options: SelfMotionOptions = SelfMotionOptions()) -> list[tuple[float, np.ndarray]]:
    """The postures on the pose's self-motion manifold through ``q_rad`` [rad] (a solution of
    the pose): ``[(s [rad], q [rad]), ...]`` sorted by ``s``, ``(0, q_rad)`` among them. ``s``
    is the signed joint-space path length; the positive side is the one whose first null
    vector raises joint 2 (deterministic). A side ends at the first posture ``accept`` refuses
    (None: every posture within the joint limits) or that does not project onto the pose."""
    q0 = np.asarray(q_rad, float).copy()
    if accept is None:
        def accept(q):
            return arm.within_limits(q)
    out = [(0.0, q0.copy())]
    n_steps = int(np.floor(options.max_travel_rad / options.step_rad + 1e-9))
    for sign in (1.0, -1.0):
        q, prev, s = q0.copy(), None, 0.0
        for _ in range(n_steps):
            null = np.linalg.svd(arm.jacobian(q))[2][-1]
            if prev is None:
                null = sign * null * (1.0 if null[2] >= 0 else -1.0)
            elif null @ prev < 0:
                null = -null
            prev = null
            q, ok = project_to_pose(arm, q + options.step_rad * null, p_target_m, R_target, options)
            s += sign * options.step_rad
            if not ok or not accept(q):
                break
            out.append((s, q.copy()))
    return sorted(out, key=lambda x: x[0])
