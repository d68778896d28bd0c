"""Admission of a reach target before any motion (checks in a fixed order).

1. finite numbers, 2. unit quaternion (|‖q‖ - 1| within tolerance, then normalised),
3. known frame, 4. inside the envelope box (x >= 0.1 m as in the paper), 5. full-pose IK
residuals under their limits (2 cm as in the paper, and an orientation limit),
6. within the policy's training distribution where that is checkable (||p*|| > 0.15 m,
sec:target_sampling). A failed check raises :class:`AdmissionError` carrying the check
name and its values; nothing moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from arm import ArmModel
from arm.ik import IKMode, IKOptions, IKSolution, solve_ik
from arm.kinematics import quat_wxyz_to_matrix
from safety.envelope import EnvelopeError, WorkspaceBox

#: Frames a target may be given in; positions are converted to the pelvis frame.
KNOWN_FRAMES = ("pelvis",)
#: Targets closer to the pelvis origin than this were never sampled in training [m] (sec:target_sampling).
TRAINING_MIN_TARGET_NORM_M = 0.15


class AdmissionError(ValueError):
    """A target was rejected. ``error`` names the check; ``values`` carries its numbers."""

    status_code = 422

    def __init__(self, error: str, message: str, **values) -> None:
        self.error, self.message, self.values = error, message, values
        super().__init__(f"{error}: {message}")

    def to_dict(self) -> dict:
        """JSON-safe body: non-finite numbers are reported as strings ("inf", "nan")."""
        def safe(v):
            if isinstance(v, float) and not np.isfinite(v):
                return str(v)
            return v

        return {"error": self.error, "message": self.message, **{k: safe(v) for k, v in self.values.items()}}


@dataclass(frozen=True)
class AdmissionLimits:
    """Attributes:
    envelope: the workspace box.
    ik_position_limit_m: largest full-pose IK position residual [m] (paper: 0.02).
    ik_orientation_limit_rad: largest full-pose IK orientation residual [rad].
    quaternion_norm_tolerance: accepted | ||q|| - 1 | [-].
    ik_options: solver settings (30 restarts as in the paper).
    """

    envelope: WorkspaceBox = field(default_factory=WorkspaceBox)
    ik_position_limit_m: float = 0.02
    ik_orientation_limit_rad: float = 0.10
    quaternion_norm_tolerance: float = 0.01
    ik_options: IKOptions = field(default_factory=IKOptions)


@dataclass(frozen=True)
class AdmittedTarget:
    """An admitted target: pose in the pelvis frame, the IK solution and its residuals."""

    p_target_m: np.ndarray
    R_target: np.ndarray
    quat_wxyz: np.ndarray
    ik: IKSolution

    def to_dict(self) -> dict:
        return {
            "position_m": self.p_target_m.tolist(), "orientation_wxyz": self.quat_wxyz.tolist(),
            "ik_position_residual_m": self.ik.position_residual_m,
            "ik_orientation_residual_rad": self.ik.orientation_residual_rad,
            "ik_solution_rad": self.ik.q_rad.tolist(), "ik_converged": self.ik.converged, "ik_starts": self.ik.starts,
        }


def admit(arm: ArmModel, position_m, orientation_wxyz, frame: str, q_current_rad: np.ndarray,
          limits: AdmissionLimits = AdmissionLimits(), seed: int = 0) -> AdmittedTarget:
    """Run the admission checks; return the admitted target or raise :class:`AdmissionError`."""
    try:
        p = np.asarray(position_m, dtype=float)
        quat = np.asarray(orientation_wxyz, dtype=float)
    except (TypeError, ValueError) as exc:
        raise AdmissionError("malformed", f"position and orientation must be numbers: {exc}") from exc
    if p.shape != (3,) or quat.shape != (4,):
        raise AdmissionError("malformed", "position needs 3 numbers [m], orientation 4 (w, x, y, z)",
                             position_shape=list(p.shape), orientation_shape=list(quat.shape))
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat))):
        raise AdmissionError("non_finite", "position and orientation must be finite")
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > limits.quaternion_norm_tolerance:
        raise AdmissionError("not_unit_quaternion", "orientation must be a unit quaternion (w, x, y, z)",
                             norm=norm, tolerance=limits.quaternion_norm_tolerance)
    quat = quat / norm
    if frame not in KNOWN_FRAMES:
        raise AdmissionError("unknown_frame", f"frame {frame!r} is not one of {list(KNOWN_FRAMES)}", frame=frame)
    try:
        limits.envelope.check(p)
    except EnvelopeError as exc:
        raise AdmissionError("outside_envelope", str(exc), axis=exc.axis, value_m=exc.value_m,
                             bound_m=exc.bound_m, side=exc.side) from exc
    if float(np.linalg.norm(p)) <= TRAINING_MIN_TARGET_NORM_M:
        raise AdmissionError("outside_training_distribution", "targets this close to the pelvis were never trained on",
                             norm_m=float(np.linalg.norm(p)), limit_m=TRAINING_MIN_TARGET_NORM_M)
    R = quat_wxyz_to_matrix(quat)
    sol = solve_ik(arm, p, R, IKMode.POSE, q_init_rad=q_current_rad, seed=seed, options=limits.ik_options)
    if sol.position_residual_m > limits.ik_position_limit_m:
        raise AdmissionError("unreachable", "no joint configuration reaches the position",
                             position_residual_m=sol.position_residual_m, limit_m=limits.ik_position_limit_m,
                             orientation_residual_rad=sol.orientation_residual_rad)
    if sol.orientation_residual_rad > limits.ik_orientation_limit_rad:
        raise AdmissionError("unreachable_orientation", "no joint configuration reaches the orientation",
                             orientation_residual_rad=sol.orientation_residual_rad,
                             limit_rad=limits.ik_orientation_limit_rad,
                             position_residual_m=sol.position_residual_m)
    return AdmittedTarget(p, R, quat, sol)
