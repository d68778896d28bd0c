"""The G1 left-arm model, loaded from the one embedded MJCF file (or a vendor model).

Frames: positions in the pelvis frame (x forward, y left, z up); rotation matrices map
end-effector coordinates to pelvis coordinates; quaternions elsewhere are (w, x, y, z).
The end-effector frame is the origin of ``left_wrist_yaw_link`` (paper sec:mdp).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from arm.errors import ArmModelError

#: Joint order of the paper (q_0..q_6), tab:joint_limits.
JOINT_NAMES: tuple[str, ...] = (
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
)
#: End-effector frame: origin of the left wrist yaw link (reference README).
EE_FRAME = "left_wrist_yaw_link"
#: Joint speed limit [rad/s], every joint (paper tab:joint_limits).
DQ_MAX_RAD_S = 2.5
N_JOINTS = 7
#: Smoothing speed of the joints' dry friction where a plan or a feed-forward models it [rad/s]:
#: F tanh(dq / s), 76 % of F at s and 96 % at 2 s. Chosen 0.05 rad/s: the joint-speed sensor's
#: noise (``policy_runtime.settle``, 0.05 rad/s white), below which a speed's sign is not known.
FRICTION_SMOOTHING_RAD_S = 0.05
#: The parameters of :meth:`ArmModel.gravity_error_regressor`, in its column order: every link's
#: mass and inertia x (1 + sigma) [-], and a point payload of mass m [kg] at c in the EE frame,
#: as m [kg] and m c [kg m] (3).
GRAVITY_ERROR_PARAMETERS: tuple[str, ...] = ("link_mass_error", "payload_kg", "payload_mx_kg_m",
                                             "payload_my_kg_m", "payload_mz_kg_m")
#: Smallest payload :meth:`ArmModel.with_load` places [kg]: below, its centre m c / m is not
#: known (chosen: 20 g, a tenth of a small apple; its torque at the 0.5 m reach is 0.1 N m,
#: the joints' dry friction).
MIN_PAYLOAD_KG = 0.02


def embedded_model_path() -> Path:
    """Absolute path of the embedded MJCF model shipped in the package."""
    return Path(str(resources.files("arm") / "models" / "g1_left_arm.xml")).resolve()


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes (hex), streamed (``hashlib.file_digest``: memory stays flat
    for a large archive, and the GIL is released while it hashes)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass
class ArmModel:
    """A 7-DOF Pinocchio model of the left arm with its limits.

    The Pinocchio model is rigid-body only: rotor armature is stored in
    ``armature_kgm2`` but zeroed in the model, so ``rnea`` is the paper's RNEA
    (eq:rnea, computed on a URDF that carries no rotor inertia).

    Not thread-safe: one ``pin.Data`` per instance; use :meth:`copy` per thread.
    """

    model: pin.Model
    source_path: Path
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    torque_limit_nm: np.ndarray
    armature_kgm2: np.ndarray
    dq_max_rad_s: np.ndarray = field(default_factory=lambda: np.full(N_JOINTS, DQ_MAX_RAD_S))
    joint_names: tuple[str, ...] = JOINT_NAMES
    ee_frame: str = EE_FRAME

    def __post_init__(self) -> None:
        self.data = self.model.createData()
        self.ee_frame_id = self.model.getFrameId(self.ee_frame)
        if self.ee_frame_id >= self.model.nframes:
            raise ArmModelError(f"frame {self.ee_frame!r} not in model {self.source_path}")

    # ------------------------------------------------------------------ helpers
    def copy(self) -> "ArmModel":
        """A copy sharing the (read-only) model with its own ``pin.Data``."""
        return ArmModel(
            self.model, self.source_path, self.q_min_rad, self.q_max_rad,
            self.torque_limit_nm, self.armature_kgm2, self.dq_max_rad_s,
            self.joint_names, self.ee_frame,
        )

    @property
    def q_centre_rad(self) -> np.ndarray:
        """Centre of the joint ranges, (q_max + q_min)/2 [rad]."""
        return 0.5 * (self.q_max_rad + self.q_min_rad)

    @property
    def q_range_rad(self) -> np.ndarray:
        """Joint ranges, q_max - q_min [rad]."""
        return self.q_max_rad - self.q_min_rad

    @property
    def source_sha256(self) -> str:
        return file_sha256(self.source_path)

    # ------------------------------------------------------------- kinematics
    def fk(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector pose in the pelvis frame.

        Args:
            q_rad: joint positions, shape (7,) [rad].
        Returns:
            (p_pelvis_ee [m], R_pelvis_ee) of shapes (3,) and (3, 3).
        """
        pin.forwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        oMf = pin.updateFramePlacement(self.model, self.data, self.ee_frame_id)
        return oMf.translation.copy(), oMf.rotation.copy()

    def fk_batch(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched :meth:`fk`: q of shape (N, 7) -> p (N, 3) [m], R (N, 3, 3)."""
        q_rad = np.asarray(q_rad, dtype=float)
        n = q_rad.shape[0]
        p = np.empty((n, 3))
        R = np.empty((n, 3, 3))
        model, data, fid = self.model, self.data, self.ee_frame_id
        for k in range(n):
            pin.forwardKinematics(model, data, q_rad[k])
            oMf = pin.updateFramePlacement(model, data, fid)
            p[k] = oMf.translation
            R[k] = oMf.rotation
        return p, R

    def link_poses(self, q_rad: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Pose (p [m], R) in the pelvis frame of every body frame, by body name."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        pin.updateFramePlacements(self.model, self.data)
        out = {}
        for fid, frame in enumerate(self.model.frames):
            if frame.type == pin.FrameType.BODY:
                M = self.data.oMf[fid]
                out[frame.name] = (M.translation.copy(), M.rotation.copy())
        return out

    def link_poses_xyzw(self, q_rad: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Pose (p [m], quaternion (x, y, z, w)) in the pelvis frame of every body frame, by
        body name (``pin.SE3ToXYZQUAT``: constructing ``pin.Quaternion`` from a rotation
        matrix leaks ~80 bytes per call in eigenpy, measured: 30 MB per 400k calls, the
        telemetry thread's 190 kB per trial of issue 16)."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        pin.updateFramePlacements(self.model, self.data)
        out = {}
        for fid, frame in enumerate(self.model.frames):
            if frame.type == pin.FrameType.BODY:
                xyzq = pin.SE3ToXYZQUAT(self.data.oMf[fid])
                out[frame.name] = (np.array(xyzq[:3]), np.array(xyzq[3:]))
        return out

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray:
        """End-effector frame Jacobian, shape (6, 7).

        Rows 0-2: linear velocity of the EE origin [m/s per rad/s]; rows 3-5: angular
        velocity [rad/s per rad/s]; both expressed in the pelvis frame
        (``LOCAL_WORLD_ALIGNED``).
        """
        q_rad = np.asarray(q_rad, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q_rad)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(
            self.model, self.data, self.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    # --------------------------------------------------------------- dynamics
    def rnea(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, ddq_rad_s2: np.ndarray) -> np.ndarray:
        """Inverse dynamics tau = M(q) ddq + C(q, dq) dq + g(q) [N m], shape (7,)."""
        return pin.rnea(self.model, self.data, np.asarray(q_rad, float),
                        np.asarray(dq_rad_s, float), np.asarray(ddq_rad_s2, float)).copy()

    def rnea_batch(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, ddq_rad_s2: np.ndarray) -> np.ndarray:
        """Batched :meth:`rnea`: inputs (N, 7) -> torques (N, 7) [N m]."""
        n = q_rad.shape[0]
        tau = np.empty((n, N_JOINTS))
        model, data = self.model, self.data
        for k in range(n):
            tau[k] = pin.rnea(model, data, q_rad[k], dq_rad_s[k], ddq_rad_s2[k])
        return tau

    @property
    def joint_damping_nm_s_per_rad(self) -> np.ndarray:
        """The joints' viscous damping [N m s/rad], (7,): the model file's (the embedded MJCF:
        0.05 each; zero where a model names none)."""
        return np.asarray(self.model.damping, dtype=float)

    @property
    def joint_friction_nm(self) -> np.ndarray:
        """The joints' dry friction [N m], (7,): the model file's (the embedded MJCF's
        ``frictionloss``, 0.1 each; zero where a model names none)."""
        return np.asarray(self.model.friction, dtype=float)

    def friction_torque(self, dq_rad_s: np.ndarray,
                        smoothing_rad_s: float = FRICTION_SMOOTHING_RAD_S) -> tuple[np.ndarray, np.ndarray]:
        """The torque the joints' friction asks of the motors at speed dq, and its slope.

        tau_f = D dq + F tanh(dq / s) [N m] and d tau_f / d dq = D + F (1 - tanh^2) / s
        [N m s/rad], elementwise over ``dq_rad_s`` of shape (..., 7) [rad/s]. Rigid-body
        RNEA (:meth:`rnea`) leaves it out; a plant with these joints needs it on top."""
        dq = np.asarray(dq_rad_s, dtype=float)
        if not smoothing_rad_s > 0:
            raise ArmModelError(f"friction smoothing must be > 0 rad/s, got {smoothing_rad_s!r}")
        t = np.tanh(dq / smoothing_rad_s)
        D, F = self.joint_damping_nm_s_per_rad, self.joint_friction_nm
        return D * dq + F * t, D + F * (1.0 - t * t) / smoothing_rad_s

    def gravity_torque(self, q_rad: np.ndarray) -> np.ndarray:
        """Static torque holding the arm at q [N m] (RNEA with zero velocity/acceleration)."""
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q_rad, float)).copy()

    def gravity_error_regressor(self, q_rad: np.ndarray) -> np.ndarray:
        """Y(q), shape (7, 5) [N m per parameter]: the static torque gravity adds at q per unit of
        theta = (sigma [-], m [kg], m c [kg m] (3)) of :data:`GRAVITY_ERROR_PARAMETERS`, so that an arm
        whose links weigh (1 + sigma) x the model's and whose hand carries a point mass m at c
        (EE frame) needs ``gravity_torque(q) + Y(q) @ theta`` to hold still, exactly (gravity is
        linear in the masses and first moments). Built on Pinocchio's joint torque regressor
        (``computeJointTorqueRegressor`` at rest): the payload adds (m, m c) to the EE's parent
        joint's inertial parameters, moved from the EE frame into that joint's."""
        q = np.asarray(q_rad, float)
        zero = np.zeros(self.model.nv)
        reg = pin.computeJointTorqueRegressor(self.model, self.data, q, zero, zero)
        frame = self.model.frames[self.ee_frame_id]
        base = 10 * (frame.parentJoint - 1)  # (m, m c (3), I (6)) per joint, joint 1 first
        col_m, col_mc = reg[:, base], reg[:, base + 1:base + 4]
        M = frame.placement  # joint <- EE: the payload's first moment in the joint's frame is m t + R (m c)
        Y = np.empty((self.model.nv, len(GRAVITY_ERROR_PARAMETERS)))
        Y[:, 0] = pin.computeGeneralizedGravity(self.model, self.data, q)
        Y[:, 1] = col_m + col_mc @ M.translation
        Y[:, 2:5] = col_mc @ M.rotation
        return Y

    def with_load(self, theta: np.ndarray, min_payload_kg: float = MIN_PAYLOAD_KG) -> "ArmModel":
        """This arm carrying the load theta of :data:`GRAVITY_ERROR_PARAMETERS`: every link's mass
        and inertia x (1 + sigma) and, when |m| >= ``min_payload_kg`` [kg], a point mass m at
        c = (m c) / m in the EE frame; the same limits, its own Pinocchio model. Its gravity is
        ``gravity_torque(q) + gravity_error_regressor(q) @ theta`` exactly (with the payload),
        and its RNEA carries the load's inertia too. Raises :class:`ArmModelError` for a theta
        that is not 5 finite numbers or a sigma <= -1."""
        th = np.asarray(theta, float)
        if th.shape != (len(GRAVITY_ERROR_PARAMETERS),) or not np.all(np.isfinite(th)) or th[0] <= -1.0:
            raise ArmModelError(f"load theta must be 5 finite numbers with sigma > -1, got {theta!r}")
        model = pin.Model(self.model)
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            model.inertias[j] = pin.Inertia(inertia.mass * (1.0 + th[0]), inertia.lever, inertia.inertia * (1.0 + th[0]))
        if abs(th[1]) >= min_payload_kg:
            frame = model.frames[self.ee_frame_id]
            c_joint = frame.placement.act(th[2:5] / th[1])  # the payload's centre in the parent joint's frame
            j = frame.parentJoint
            model.inertias[j] = model.inertias[j] + pin.Inertia(float(th[1]), c_joint, np.zeros((3, 3)))
        return ArmModel(model, self.source_path, self.q_min_rad, self.q_max_rad, self.torque_limit_nm,
                        self.armature_kgm2, self.dq_max_rad_s, self.joint_names, self.ee_frame)

    def tau0_nm(self) -> np.ndarray:
        """The power model's static baseline torque tau_0 = RNEA(q=0, 0, 0) [N m] (eq:delta_tau)."""
        return self.gravity_torque(np.zeros(N_JOINTS))

    def within_limits(self, q_rad: np.ndarray, margin_rad: float = 0.0) -> bool:
        q_rad = np.asarray(q_rad)
        return bool(np.all(q_rad >= self.q_min_rad + margin_rad) and np.all(q_rad <= self.q_max_rad - margin_rad))


def _arm_from_pin_model(model: pin.Model, source: Path) -> ArmModel:
    names = [model.names[i] for i in range(1, model.njoints)]
    if tuple(names) != JOINT_NAMES:
        raise ArmModelError(f"{source}: joints {names} are not the G1 left arm {list(JOINT_NAMES)}")
    if model.nq != N_JOINTS or model.nv != N_JOINTS:
        raise ArmModelError(f"{source}: nq={model.nq}, nv={model.nv}; expected 7 revolute joints")
    q_min = np.array(model.lowerPositionLimit, dtype=float)
    q_max = np.array(model.upperPositionLimit, dtype=float)
    if not (np.all(np.isfinite(q_min)) and np.all(np.isfinite(q_max)) and np.all(q_max > q_min)):
        raise ArmModelError(f"{source}: joint limits missing or inverted: {q_min} .. {q_max}")
    torque = np.array(model.effortLimit, dtype=float)
    armature = np.array(model.armature, dtype=float)
    model.armature[:] = 0.0  # rigid-body RNEA, as the paper (see ArmModel docstring)
    return ArmModel(model, source, q_min, q_max, torque, armature)


def load_arm_model(path: str | Path | None = None) -> ArmModel:
    """Load the embedded G1 left-arm MJCF (default) or another 7-DOF arm MJCF/URDF file."""
    path = Path(path) if path is not None else embedded_model_path()
    if not path.is_file():
        raise ArmModelError(f"model file not found: {path}")
    try:
        if path.suffix.lower() == ".urdf":
            model = pin.buildModelFromUrdf(str(path))
        else:
            model = pin.buildModelFromMJCF(str(path))
    except Exception as exc:  # Pinocchio raises bare RuntimeError/ValueError
        raise ArmModelError(f"cannot parse {path}: {exc}") from exc
    return _arm_from_pin_model(model, path.resolve())


def load_vendor_model(path: str | Path, q_locked_rad: dict[str, float] | None = None) -> ArmModel:
    """Reduce a full G1 model (URDF or MJCF) to the 7-DOF left arm.

    Every joint other than the seven of :data:`JOINT_NAMES` is locked at its neutral
    configuration (Pinocchio ``buildReducedModel``), or at a value given in
    ``q_locked_rad`` by joint name [rad]. A floating base, if any, is locked at identity,
    so positions are in the root (pelvis) frame.
    """
    path = Path(path)
    if not path.is_file():
        raise ArmModelError(f"model file not found: {path}")
    try:
        full = pin.buildModelFromUrdf(str(path)) if path.suffix.lower() == ".urdf" else pin.buildModelFromMJCF(str(path))
    except Exception as exc:
        raise ArmModelError(f"cannot parse {path}: {exc}") from exc
    names = [full.names[i] for i in range(1, full.njoints)]
    missing = [j for j in JOINT_NAMES if j not in names]
    if missing:
        raise ArmModelError(f"{path}: missing arm joints {missing}")
    q_ref = pin.neutral(full)
    for name, value in (q_locked_rad or {}).items():
        if name not in names:
            raise ArmModelError(f"{path}: no joint {name!r} to lock")
        jid = full.getJointId(name)
        q_ref[full.joints[jid].idx_q] = value
    lock_ids = [full.getJointId(n) for n in names if n not in JOINT_NAMES]
    reduced = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full
    order = [reduced.names[i] for i in range(1, reduced.njoints)]
    if tuple(order) != JOINT_NAMES:
        raise ArmModelError(f"{path}: reduced joint order {order} differs from {list(JOINT_NAMES)}")
    return _arm_from_pin_model(reduced, path.resolve())
