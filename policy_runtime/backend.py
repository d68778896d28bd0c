"""The backend interface the control loop needs, declared as a Protocol.

Backends (kinematic, MuJoCo, the Zenoh robot link) implement it without importing the
loop. Arrays are in the paper's joint order (``arm.JOINT_NAMES``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class JointState:
    """Latest joint state of the arm.

    Attributes:
        q_rad: joint positions [rad], (7,).
        dq_rad_s: joint velocities [rad/s], (7,).
        tau_nm: joint torques [N m], (7,): measured (robot), applied (MuJoCo) or
            RNEA of the realised motion (kinematic backend).
        stamp_s: time of the sample on the backend's clock [s] (robot: tick / 1000).
        seq: sample counter; increases by at least 1 with every new sample.
        power_w: measured electrical power [W] when the backend provides it, else nan.
    """

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    stamp_s: float
    seq: int
    power_w: float = float("nan")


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

    def predicted_torque_nm(self, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> np.ndarray:
        """Torque the driver law produces at state (q, dq), before actuator clipping [N m]."""
        return (self.kp_nm_per_rad * (self.q_target_rad - q_rad)
                + self.kd_nm_s_per_rad * (self.dq_cmd_rad_s - dq_rad_s) + self.tau_ff_nm)

    @staticmethod
    def hold(q_rad: np.ndarray, kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray) -> "JointCommand":
        """Hold position q with the given gains, zero velocity and feed-forward."""
        z = np.zeros(7)
        return JointCommand(np.asarray(q_rad, float).copy(), z, np.asarray(kp_nm_per_rad, float),
                            np.asarray(kd_nm_s_per_rad, float), z.copy())


class BackendError(RuntimeError):
    """A backend cannot serve a request (not connected, closed, bad command)."""


@runtime_checkable
class Backend(Protocol):
    """What the 100 Hz loop needs from a robot or a simulator.

    Simulated backends advance their physics by one control period ``dt_s`` inside
    ``write_command`` (lock-step); the robot link returns at once and the robot moves
    on its own clock. ``read_state`` never blocks: it returns the latest sample.
    """

    name: str
    dt_s: float

    def read_state(self) -> JointState: ...

    def write_command(self, command: JointCommand) -> None: ...

    def reset(self, q_rad: np.ndarray) -> None: ...

    def close(self) -> None: ...
