"""Admission of a reach target before any motion (checks in a fixed order).

1. finite numbers, 2. unit quaternion (|‖q‖ - 1| within tolerance, then normalised),
3. known frame, 4. inside the envelope box (x >= 0.1 m as in the paper), 5. full-pose IK
residuals under their limits (2 cm as in the paper, and an orientation limit),
6. within the policy's training distribution where that is checkable (||p*|| > 0.15 m,
sec:target_sampling). With a collision model (``arm.collision``): before the envelope, the
target point must lie outside the body and the scene; the IK prefers solutions clear of
them by the margin; the IK solution must be clear by the margin; and every step of the
path the chosen controller will take (its rollout, a callable) must be clear by the margin,
or at least no closer than where the arm starts (an arm that starts close may move away).
A failed check raises :class:`AdmissionError` carrying the check name and its values
(``self_collision`` or ``obstacle_collision``: the pair, the distance, the margin and where:
``target_point``, ``target`` or ``path`` with the step, its time and the hand position);
nothing moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from arm import ArmModel
from arm.collision import Clearance, CollisionModel
from safety.proximity import CLOSING_SPEED_MIN_M_S, GUARD_LOOKAHEAD_S, GUARD_MARGIN_M
from arm.ik import IKMode, IKOptions, IKSolution, solve_ik
from arm.kinematics import quat_wxyz_to_matrix
from safety.envelope import EnvelopeError, WorkspaceBox

#: Frames a target may be given in; positions are converted to the pelvis frame.
KNOWN_FRAMES = ("pelvis",)
#: Targets closer to the pelvis origin than this were never sampled in training [m] (sec:target_sampling).
TRAINING_MIN_TARGET_NORM_M = 0.15
#: Clearance every admitted configuration keeps from the body and the scene [m]: the
#: runtime guard's 5 mm (``safety.proximity``) plus 10 mm for a foreign plant's tracking
#: error about the planned path (ours; the paths of tests/test_collision.py's MuJoCo
#: campaign strayed less, see the README's collision section).
COLLISION_MARGIN_M = 0.015
#: A path that starts closer than the margin may come no closer than its start, less this [m].
PATH_START_SLACK_M = 0.001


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


#: Admission's IK abandons a start whose cost fell by less than 5 % over this many
#: iterations [iterations] (``arm.ik.IKOptions.stall_window``: the same converged set and
#: residuals on 300 envelope targets, p95 0.38 -> 0.05 s; ``benchmarks/bench_ik.py``).
ADMISSION_IK_STALL_WINDOW = 10


@dataclass(frozen=True)
class AdmissionLimits:
    """Attributes:
    envelope: the workspace box.
    ik_position_limit_m: largest full-pose IK position residual [m] (paper: 0.02).
    ik_orientation_limit_rad: largest full-pose IK orientation residual [rad].
    quaternion_norm_tolerance: accepted | ||q|| - 1 | [-].
    ik_options: solver settings (30 restarts as in the paper; stalled starts abandoned).
    collision_margin_m: clearance from the body and the scene [m] (:data:`COLLISION_MARGIN_M`).
    guard_margin_m, guard_lookahead_s: the runtime guard's (a path it would trip on is refused).
    """

    envelope: WorkspaceBox = field(default_factory=WorkspaceBox)
    ik_position_limit_m: float = 0.02
    ik_orientation_limit_rad: float = 0.10
    quaternion_norm_tolerance: float = 0.01
    ik_options: IKOptions = field(default_factory=lambda: IKOptions(stall_window=ADMISSION_IK_STALL_WINDOW))
    collision_margin_m: float = COLLISION_MARGIN_M
    guard_margin_m: float = GUARD_MARGIN_M
    guard_lookahead_s: float = GUARD_LOOKAHEAD_S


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


def _collision_error(c: Clearance, margin_m: float, where: str, **values) -> AdmissionError:
    error = "obstacle_collision" if c.obstacle else "self_collision"
    what = "the scene" if c.obstacle else "the robot's own body"
    return AdmissionError(error, f"{where.replace('_', ' ')}: {c.pair[0]} comes within {c.distance_m * 1e3:.1f} mm "
                                 f"of {c.pair[1]} ({what}; margin {margin_m * 1e3:.1f} mm)",
                          pair=list(c.pair), distance_m=c.distance_m, margin_m=margin_m, where=where, **values)


def check_path(arm: ArmModel, collision: CollisionModel, q_path_rad: np.ndarray, dt_s: float, margin_m: float,
               guard_margin_m: float = GUARD_MARGIN_M, guard_lookahead_s: float = GUARD_LOOKAHEAD_S) -> None:
    """Every step of a planned path clear by ``margin_m`` [m], or no closer than its start
    (less :data:`PATH_START_SLACK_M`), and none where the runtime guard
    (``safety.proximity``, its margin [m] and lookahead [s]) would trip on the nominal plant:
    closing in at v = (d_k - d_k+1) / dt with d_k - v lookahead below its margin (``rule``
    ``approach``). Raises the first failing step."""
    D = np.array([collision.distances(q) for q in q_path_rad])  # (steps, pairs) [m]
    if D.size == 0:
        return
    d = D.min(axis=1)
    d0 = float(d[0])
    allowed = min(margin_m, d0 - PATH_START_SLACK_M)
    closing = np.zeros_like(D)
    closing[:-1] = (D[:-1] - D[1:]) / dt_s  # per pair, as the guard sees it [m/s]
    predicted = D - np.maximum(closing, 0.0) * guard_lookahead_s
    approach = (closing > CLOSING_SPEED_MIN_M_S) & (np.minimum(D, predicted) < guard_margin_m)
    bad_clear = d < allowed
    bad_approach = approach.any(axis=1)
    bad = np.flatnonzero(bad_clear | bad_approach)
    if len(bad):
        k = int(bad[0])
        j = int(np.argmin(D[k])) if bad_clear[k] else int(np.flatnonzero(approach[k])[np.argmin(predicted[k][approach[k]])])
        c = collision.clearance_of(j, float(D[k, j]))
        q = q_path_rad[k]
        p, _ = arm.fk(q)
        raise _collision_error(c, margin_m, "path", step=k, t_s=k * dt_s, steps=len(q_path_rad),
                               rule="clearance" if bad_clear[k] else "approach",
                               closing_speed_m_s=float(closing[k, j]), predicted_distance_m=float(predicted[k, j]),
                               ee_position_m=p.tolist(), q_rad=np.asarray(q).tolist(), start_distance_m=d0)


def check_ik_seed(arm: ArmModel, ik_seed_rad) -> np.ndarray:
    """A request's IK seed as joint angles [rad] (7,); raises :class:`AdmissionError`
    ``malformed`` (``field: ik_seed_rad``) unless it is that many finite angles within the
    joint limits."""
    seed_q = np.asarray(ik_seed_rad, dtype=float)
    if seed_q.shape != arm.q_min_rad.shape or not np.all(np.isfinite(seed_q)) or not arm.within_limits(seed_q):
        raise AdmissionError("malformed", f"ik_seed_rad must be {len(arm.q_min_rad)} finite joint angles [rad] within the "
                             "joint limits", field="ik_seed_rad",
                             q_min_rad=arm.q_min_rad.tolist(), q_max_rad=arm.q_max_rad.tolist())
    return seed_q


def admit(arm: ArmModel, position_m, orientation_wxyz, frame: str, q_current_rad: np.ndarray,
          limits: AdmissionLimits = AdmissionLimits(), seed: int = 0, collision: CollisionModel | None = None,
          path: Callable[[np.ndarray], tuple[np.ndarray, float]] | None = None,
          ik_seed_rad: np.ndarray | None = None) -> AdmittedTarget:
    """Run the admission checks; return the admitted target or raise :class:`AdmissionError`.

    Args:
        collision: the body and the scene (None: no collision checks).
        path: q_ik [rad] (7,) -> (the configurations of the path the controller will take
            from ``q_current_rad`` [rad] (N, 7), its tick period [s]); checked with ``collision``.
        ik_seed_rad: the IK's first guess [rad] (7,), within the joint limits (None: ``q_current_rad``):
            the goal is the posture nearest it.
    """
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
    margin = limits.collision_margin_m
    if collision is not None:
        c = collision.point_clearance(p)
        if c.distance_m < 0.0:
            raise _collision_error(c, margin, "target_point", position_m=p.tolist())
    try:
        limits.envelope.check(p)
    except EnvelopeError as exc:
        raise AdmissionError("outside_envelope", str(exc), axis=exc.axis, value_m=exc.value_m,
                             bound_m=exc.bound_m, side=exc.side) from exc
    if float(np.linalg.norm(p)) <= TRAINING_MIN_TARGET_NORM_M:
        raise AdmissionError("outside_training_distribution", "targets this close to the pelvis were never trained on",
                             norm_m=float(np.linalg.norm(p)), limit_m=TRAINING_MIN_TARGET_NORM_M)
    R = quat_wxyz_to_matrix(quat)
    clear = None if collision is None else (lambda q: collision.clearance(q).distance_m >= margin)
    q_init = q_current_rad if ik_seed_rad is None else check_ik_seed(arm, ik_seed_rad)
    sol = solve_ik(arm, p, R, IKMode.POSE, q_init_rad=q_init, seed=seed,
                   options=limits.ik_options,
                   accept=clear)
    if sol.position_residual_m > limits.ik_position_limit_m:
        raise AdmissionError("unreachable", "no joint configuration reaches the position",
                             position_residual_m=sol.position_residual_m, limit_m=limits.ik_position_limit_m,
                             orientation_residual_rad=sol.orientation_residual_rad)
    if sol.orientation_residual_rad > limits.ik_orientation_limit_rad:
        raise AdmissionError("unreachable_orientation", "no joint configuration reaches the orientation",
                             orientation_residual_rad=sol.orientation_residual_rad,
                             limit_rad=limits.ik_orientation_limit_rad,
                             position_residual_m=sol.position_residual_m)
    if collision is not None:
        c = collision.clearance(sol.q_rad)
        if c.distance_m < margin:
            raise _collision_error(c, margin, "target", q_rad=sol.q_rad.tolist())
        if path is not None:
            q_path, dt_s = path(sol.q_rad)
            check_path(arm, collision, q_path, dt_s, margin, limits.guard_margin_m, limits.guard_lookahead_s)
    return AdmittedTarget(p, R, quat, sol)
