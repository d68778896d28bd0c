"""The joint state and command every backend and the control loop above them share.

Arrays are in the paper's joint order (``arm.JOINT_NAMES``).

Backends accept *any* command object that has the five attributes of
:class:`JointCommand` (``q_target_rad``, ``dq_cmd_rad_s``, ``kp_nm_per_rad``,
``kd_nm_s_per_rad``, ``tau_ff_nm``), e.g. ``safety.PdCommand``; :func:`command_arrays`
reads and validates them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hw_interface.errors import InvalidCommandError

#: Control period Delta t of the 100 Hz loop [s] (paper sec:mdp; policy_runtime.mdp.dt_s).
CONTROL_PERIOD_S = 0.01
#: Number of arm joints [-] (paper tab:joint_limits).
N_JOINTS = 7
#: Attribute names a command object must carry, in the order :func:`command_arrays` returns.
COMMAND_FIELDS: tuple[str, ...] = ("q_target_rad", "dq_cmd_rad_s", "kp_nm_per_rad", "kd_nm_s_per_rad", "tau_ff_nm")


@dataclass(frozen=True)
class JointState:
    """Latest joint state of the arm.

    Attributes:
        q_rad: joint positions [rad], (7,).
        dq_rad_s: joint velocities [rad/s], (7,).
        tau_nm: joint torques [N m], (7,): measured (robot), applied torque averaged over
            the control period (MuJoCo) or RNEA of the realised motion (kinematic backend),
            the motors' estimate (robot: ``MotorState_.tau_est``).
        stamp_s: time of the sample on the backend's clock [s] (robot: tick / 1000).
        seq: sample counter; increases by at least 1 with every new sample (robot: the
            number of distinct ticks received, monotonic across robot restarts).
        power_w: measured electrical power [W] when the backend provides it, else nan.
        received_s: ``time.monotonic()`` at which the backend received the sample [s]
            (the robot link); nan when the backend does not know it (simulators, whose
            samples are produced on demand). The stale-state watchdog measures the age of
            a real-time sample from it.
        health: what the robot reports about itself with this sample
            (``robot_link.health.RobotHealth``: temperatures, motor error bits, robot type,
            waist, IMU); None on a backend that reports none (the simulators).
    """

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    stamp_s: float
    seq: int
    power_w: float = float("nan")
    received_s: float = float("nan")
    health: object | None = None


@dataclass(frozen=True)
class JointCommand:
    """One command to the joint drivers (the motor law of the reference README):
    tau = kp (q_target - q) + kd (dq_cmd - dq) + tau_ff, clipped to the actuator limits.

    Attributes:
        q_target_rad: position targets [rad], (7,).
        dq_cmd_rad_s: velocity commands [rad/s], (7,).
        kp_nm_per_rad: position gains [N m/rad], (7,).
        kd_nm_s_per_rad: velocity gains [N m s/rad], (7,).
        tau_ff_nm: feed-forward torques [N m], (7,).
    """

    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nm_s_per_rad: np.ndarray
    tau_ff_nm: np.ndarray

    @staticmethod
    def hold(q_rad: np.ndarray, kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray) -> "JointCommand":
        """Hold position q with the given gains, zero velocity and feed-forward."""
        z = np.zeros(7)
        return JointCommand(np.asarray(q_rad, float).copy(), z, np.asarray(kp_nm_per_rad, float),
                            np.asarray(kd_nm_s_per_rad, float), z.copy())


def joint_array(name: str, value: object, n_joints: int = N_JOINTS) -> np.ndarray:
    """``value`` as a finite float array of shape (n_joints,), or :class:`InvalidCommandError`."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidCommandError(name, "shape", detail=f"not numeric: {exc}") from exc
    if arr.shape != (n_joints,):
        raise InvalidCommandError(name, "shape", shape=arr.shape, detail=f"expected ({n_joints},)")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise InvalidCommandError(name, "non_finite", shape=arr.shape, index=i, value=float(arr[i]))
    return arr


def command_arrays(command: object, n_joints: int = N_JOINTS) -> tuple[np.ndarray, ...]:
    """Validated (q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad, tau_ff_nm) of any
    object carrying the :data:`COMMAND_FIELDS` attributes; each a finite (n_joints,) array.

    Raises:
        InvalidCommandError: an attribute is missing, has the wrong shape or is not finite.
    """
    fast = tuple(getattr(command, name, None) for name in COMMAND_FIELDS)
    shape = (n_joints,)
    # the tick's path: plain (n,) float64 arrays, all finite (a dot product of an array with
    # itself is finite exactly when every entry is, up to an overflow that takes the
    # checking path below)
    if all(type(a) is np.ndarray and a.shape == shape and a.dtype == np.float64 for a in fast) \
            and math.isfinite(np.dot(fast[0], fast[0]) + np.dot(fast[1], fast[1]) + np.dot(fast[2], fast[2])
                              + np.dot(fast[3], fast[3]) + np.dot(fast[4], fast[4])):
        return fast
    out = []
    for name in COMMAND_FIELDS:
        if not hasattr(command, name):
            raise InvalidCommandError(name, "missing", detail=f"{type(command).__name__} has no {name}")
        out.append(joint_array(name, getattr(command, name), n_joints))
    return tuple(out)


def within_range(name: str, q_rad: np.ndarray, q_min_rad: np.ndarray, q_max_rad: np.ndarray) -> np.ndarray:
    """``q_rad`` unchanged if q_min <= q <= q_max per joint, else :class:`InvalidCommandError`."""
    bad = np.flatnonzero((q_rad < q_min_rad) | (q_rad > q_max_rad))
    if bad.size:
        i = int(bad[0])
        raise InvalidCommandError(name, "out_of_range", shape=q_rad.shape, index=i, value=float(q_rad[i]),
                                  detail=f"limits [{q_min_rad[i]:.4f}, {q_max_rad[i]:.4f}] rad")
    return q_rad
