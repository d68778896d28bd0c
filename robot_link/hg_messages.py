"""The unitree_hg low-level messages as Python values: ``MotorCmd_``, ``LowCmd_`` (and
the left-arm command the backend sends), ``IMUState_``, ``LowState_``, and the left-arm
slice of a LowState_ the fast decoder returns. Constructors validate every field against
its wire type (:func:`robot_link.cdr.wire_array`); decoders build them without
(:func:`robot_link.cdr.trusted`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot_link.cdr import FieldShapeError, wire_array, wire_scalar
from robot_link.hg_layout import (
    ARM_N_MOTORS,
    ARM_SDK_WEIGHT_INDEX,
    LEFT_ARM_MOTOR_INDICES,
    MODE_MACHINE_29DOF,
    MODE_PR_PR,
    NUM_MOTORS,
)


@dataclass(frozen=True, slots=True)
class MotorCmd:
    """One ``MotorCmd_``. Driver law: tau_out = kp (q - q_meas) + kd (dq - dq_meas) + tau."""

    mode: int = 0
    q_rad: float = 0.0
    dq_rad_s: float = 0.0
    tau_nm: float = 0.0
    kp_nm_per_rad: float = 0.0
    kd_nm_s_per_rad: float = 0.0
    reserve: int = 0


@dataclass(frozen=True, eq=False)
class LowCmd:
    """``LowCmd_``, per-motor members as length-35 arrays (index = motor index).

    Attributes:
        mode_pr: 0 = PR (README).
        mode_machine: copied from the robot's LowState (5 = 29-DOF).
        motor_mode: uint8 (35,).
        q_rad, dq_rad_s, tau_nm: float32 (35,) position / velocity / feed-forward torque
            targets. On ``rt/arm_sdk``, ``q_rad[29]`` carries the blend weight 0..1 [1].
        kp_nm_per_rad, kd_nm_s_per_rad: float32 (35,) gains.
        motor_reserve: uint32 (35,).
        reserve: uint32 (4,).
        crc: uint32; ignored by :func:`encode_low_cmd` (which computes it), set by
            :func:`decode_low_cmd`.

    The arrays are owned by the instance (copied on construction); mutating them in
    place is allowed, the dataclass only forbids rebinding.
    """

    mode_pr: int = MODE_PR_PR
    mode_machine: int = MODE_MACHINE_29DOF
    motor_mode: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.uint8))
    q_rad: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    dq_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    tau_nm: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    kp_nm_per_rad: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    kd_nm_s_per_rad: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    motor_reserve: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.uint32))
    reserve: np.ndarray = field(default_factory=lambda: np.zeros(4, np.uint32))
    crc: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        n = (NUM_MOTORS,)
        s(self, "mode_pr", wire_scalar("mode_pr", self.mode_pr, "u1"))
        s(self, "mode_machine", wire_scalar("mode_machine", self.mode_machine, "u1"))
        s(self, "motor_mode", wire_array("motor_mode", self.motor_mode, "u1", n).copy())
        for name in ("q_rad", "dq_rad_s", "tau_nm", "kp_nm_per_rad", "kd_nm_s_per_rad"):
            s(self, name, wire_array(name, getattr(self, name), "<f4", n).copy())
        s(self, "motor_reserve", wire_array("motor_reserve", self.motor_reserve, "<u4", n).copy())
        s(self, "reserve", wire_array("reserve", self.reserve, "<u4", (4,)).copy())
        s(self, "crc", wire_scalar("crc", self.crc, "<u4"))

    def motor(self, index: int) -> MotorCmd:
        """The command of motor ``index`` as a :class:`MotorCmd`."""
        return MotorCmd(
            mode=int(self.motor_mode[index]),
            q_rad=float(self.q_rad[index]),
            dq_rad_s=float(self.dq_rad_s[index]),
            tau_nm=float(self.tau_nm[index]),
            kp_nm_per_rad=float(self.kp_nm_per_rad[index]),
            kd_nm_s_per_rad=float(self.kd_nm_s_per_rad[index]),
            reserve=int(self.motor_reserve[index]),
        )


def left_arm_command(
    q_rad: np.ndarray,
    dq_rad_s: np.ndarray,
    tau_nm: np.ndarray,
    kp_nm_per_rad: np.ndarray,
    kd_nm_s_per_rad: np.ndarray,
    *,
    motor_mode: int,
    mode_machine: int = MODE_MACHINE_29DOF,
    arm_sdk_weight: float | None = None,
) -> LowCmd:
    """LowCmd_ commanding motors 15..21 (left arm order, each argument shape (7,)).

    All other motors stay zero (mode 0, kp = kd = 0). With ``arm_sdk_weight`` (for
    ``rt/arm_sdk``) the blend weight in [0, 1] is written to ``q_rad[29]``.

    Raises:
        FieldShapeError: an argument is not (7,), or the weight is outside [0, 1].
    """
    cmd = LowCmd(mode_machine=mode_machine)
    idx = list(LEFT_ARM_MOTOR_INDICES)
    arm = (ARM_N_MOTORS,)
    cmd.motor_mode[idx] = wire_scalar("motor_mode", motor_mode, "u1")
    cmd.q_rad[idx] = wire_array("q_rad", q_rad, "<f4", arm)
    cmd.dq_rad_s[idx] = wire_array("dq_rad_s", dq_rad_s, "<f4", arm)
    cmd.tau_nm[idx] = wire_array("tau_nm", tau_nm, "<f4", arm)
    cmd.kp_nm_per_rad[idx] = wire_array("kp_nm_per_rad", kp_nm_per_rad, "<f4", arm)
    cmd.kd_nm_s_per_rad[idx] = wire_array("kd_nm_s_per_rad", kd_nm_s_per_rad, "<f4", arm)
    if arm_sdk_weight is not None:
        if not 0.0 <= float(arm_sdk_weight) <= 1.0:
            raise FieldShapeError("arm_sdk_weight", "a value in [0, 1]", arm_sdk_weight)
        cmd.q_rad[ARM_SDK_WEIGHT_INDEX] = arm_sdk_weight
    return cmd


@dataclass(frozen=True, eq=False)
class ImuState:
    """``IMUState_``: quaternion (w, x, y, z) [1], gyroscope [rad/s], accelerometer
    [m/s^2], rpy [rad] (float32 arrays), temperature [degC]."""

    quaternion_wxyz: np.ndarray = field(default_factory=lambda: np.array([1, 0, 0, 0], np.float32))
    gyroscope_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    accelerometer_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    rpy_rad: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    temperature_c: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "quaternion_wxyz", wire_array("quaternion_wxyz", self.quaternion_wxyz, "<f4", (4,)).copy())
        for name in ("gyroscope_rad_s", "accelerometer_m_s2", "rpy_rad"):
            s(self, name, wire_array(name, getattr(self, name), "<f4", (3,)).copy())
        s(self, "temperature_c", wire_scalar("temperature_c", self.temperature_c, "<i2"))


@dataclass(frozen=True, eq=False)
class LowState:
    """``LowState_``, per-motor members as arrays with leading dimension 35.

    Attributes:
        version: uint32 (2,).
        mode_pr, mode_machine: as in LowCmd_.
        tick_ms: uint32 millisecond counter.
        imu: :class:`ImuState`.
        motor_mode: uint8 (35,).
        q_rad, dq_rad_s, ddq_rad_s2, tau_est_nm: float32 (35,) measured position,
            velocity, acceleration, estimated torque.
        motor_temperature_c: int16 (35, 2).
        vol_v: float32 (35,) motor supply voltage [V].
        sensor: uint32 (35, 2); motorstate: uint32 (35,); motor_reserve: uint32 (35, 4).
        wireless_remote: uint8 (40,); reserve: uint32 (4,); crc: uint32 (carried as is).
    """

    version: np.ndarray = field(default_factory=lambda: np.zeros(2, np.uint32))
    mode_pr: int = MODE_PR_PR
    mode_machine: int = MODE_MACHINE_29DOF
    tick_ms: int = 0
    imu: ImuState = field(default_factory=ImuState)
    motor_mode: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.uint8))
    q_rad: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    dq_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    ddq_rad_s2: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    tau_est_nm: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    motor_temperature_c: np.ndarray = field(default_factory=lambda: np.zeros((NUM_MOTORS, 2), np.int16))
    vol_v: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.float32))
    sensor: np.ndarray = field(default_factory=lambda: np.zeros((NUM_MOTORS, 2), np.uint32))
    motorstate: np.ndarray = field(default_factory=lambda: np.zeros(NUM_MOTORS, np.uint32))
    motor_reserve: np.ndarray = field(default_factory=lambda: np.zeros((NUM_MOTORS, 4), np.uint32))
    wireless_remote: np.ndarray = field(default_factory=lambda: np.zeros(40, np.uint8))
    reserve: np.ndarray = field(default_factory=lambda: np.zeros(4, np.uint32))
    crc: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        n = (NUM_MOTORS,)
        s(self, "version", wire_array("version", self.version, "<u4", (2,)).copy())
        s(self, "mode_pr", wire_scalar("mode_pr", self.mode_pr, "u1"))
        s(self, "mode_machine", wire_scalar("mode_machine", self.mode_machine, "u1"))
        s(self, "tick_ms", wire_scalar("tick_ms", self.tick_ms, "<u4"))
        if not isinstance(self.imu, ImuState):
            raise FieldShapeError("imu", "ImuState", type(self.imu).__name__)
        s(self, "motor_mode", wire_array("motor_mode", self.motor_mode, "u1", n).copy())
        for name in ("q_rad", "dq_rad_s", "ddq_rad_s2", "tau_est_nm", "vol_v"):
            s(self, name, wire_array(name, getattr(self, name), "<f4", n).copy())
        s(self, "motor_temperature_c", wire_array("motor_temperature_c", self.motor_temperature_c, "<i2", (NUM_MOTORS, 2)).copy())
        s(self, "sensor", wire_array("sensor", self.sensor, "<u4", (NUM_MOTORS, 2)).copy())
        s(self, "motorstate", wire_array("motorstate", self.motorstate, "<u4", n).copy())
        s(self, "motor_reserve", wire_array("motor_reserve", self.motor_reserve, "<u4", (NUM_MOTORS, 4)).copy())
        s(self, "wireless_remote", wire_array("wireless_remote", self.wireless_remote, "u1", (40,)).copy())
        s(self, "reserve", wire_array("reserve", self.reserve, "<u4", (4,)).copy())
        s(self, "crc", wire_scalar("crc", self.crc, "<u4"))


@dataclass(frozen=True, slots=True, eq=False)
class ArmState:
    """Left-arm slice of a LowState_ (motors 15..21, order of LEFT_ARM_MOTOR_INDICES).

    Attributes:
        q_rad, dq_rad_s, tau_est_nm: float64 (7,).
        tick_ms: robot millisecond counter.
        mode_machine: robot type (5 = 29-DOF).
    """

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_est_nm: np.ndarray
    tick_ms: int
    mode_machine: int
    temperature_c: np.ndarray | None = None
    motorstate: np.ndarray | None = None
    waist_q_rad: np.ndarray | None = None
    imu_quaternion_wxyz: np.ndarray | None = None

