"""What the G1 reports about its own health, as plain data (bottom layer).

Source of every fact: ``/work/shared/reference/README.md``, section "Robot health": the
``MotorState_.temperature`` pair (casing, winding) [degC], the ``motorstate`` error bit
table (Unitree docs), ``mode_machine`` (4 = 23-DoF, 5 = 29-DoF, 6 = 27-DoF), the waist
motors 12..14 and the pelvis IMU of ``LowState_``. Limits and what to do about them are
the safety layer's (``safety.health``); this module only names and carries the values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: ``MotorState_.motorstate`` error bits -> snake_case name (reference README, Unitree docs;
#: any non-zero value is a fault in the SDK examples). Ordered by bit value.
MOTORSTATE_BITS: dict[int, str] = {
    0x1: "overcurrent",
    0x2: "transient_overvoltage",
    0x4: "sustained_overvoltage",
    0x8: "transient_undervoltage",
    0x10: "chip_overheat",
    0x20: "mos_overheat",
    0x40: "mos_temperature_anomaly",
    0x80: "shell_overheat",
    0x100: "shell_temperature_anomaly",
    0x200: "winding_overheat",
    0x400: "rotor_encoder_1_error",
    0x800: "rotor_encoder_2_error",
    0x1000: "output_encoder_error",
    0x2000: "calibration_data_error",
    0x4000: "abnormal_reset",
    0x8000: "motor_locked",
    0x40000000: "pc_connection_timeout",
    0x80000000: "motor_disconnected",
}
#: Motor indices of the waist: yaw 12, roll 13, pitch 14 (reference README "waist 12-14";
#: the order is unitree_sdk2's G1 joint index: WaistYaw, WaistRoll, WaistPitch).
WAIST_MOTOR_INDICES: tuple[int, ...] = (12, 13, 14)
WAIST_JOINT_NAMES: tuple[str, ...] = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
#: ``mode_machine`` values (reference README).
MODE_MACHINE_NAMES: dict[int, str] = {4: "g1_23dof", 5: "g1_29dof", 6: "g1_27dof"}


def motorstate_names(bits: int) -> tuple[str, ...]:
    """Names of the set bits of a ``motorstate`` word, lowest bit first; a bit the table
    does not know is named ``unknown_0x<hex>``. Empty for 0."""
    bits = int(bits) & 0xFFFFFFFF
    out = []
    for i in range(32):
        b = 1 << i
        if bits & b:
            out.append(MOTORSTATE_BITS.get(b, f"unknown_0x{b:x}"))
    return tuple(out)


def tilt_from_quaternion_wxyz(q_wxyz: np.ndarray) -> float:
    """Angle between the pelvis z axis and the world's vertical [rad] for the IMU's unit
    quaternion (w, x, y, z): arccos of R[2, 2] = 1 - 2 (x^2 + y^2). nan for a zero quaternion."""
    w, x, y, z = (float(v) for v in q_wxyz)
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 0:
        return float("nan")
    c = 1.0 - 2.0 * (x * x + y * y) / n2
    return math.acos(max(-1.0, min(1.0, c)))


@dataclass(frozen=True, slots=True, eq=False)
class RobotHealth:
    """The health fields of one ``LowState_`` sample (arrays in the left arm's joint order,
    motors 15..21).

    Attributes:
        temperature_c: (7, 2) float: [:, 0] casing, [:, 1] winding temperature [degC].
        motorstate: (7,) int: the arm motors' error bits (0: healthy).
        mode_machine: robot type the robot reports (5 = 29-DoF).
        waist_q_rad: (3,) measured waist yaw, roll, pitch [rad].
        imu_quaternion_wxyz: (4,) pelvis IMU orientation (w, x, y, z) [1].
        tick_ms: the sample's robot tick [ms].
        motor_error_since_s: ``time.monotonic()`` at which the first sample of the current
            run of samples with a non-zero arm ``motorstate`` was received [s]; nan while
            every arm motor is healthy (the latency of a motor-error stop counts from it).
    """

    temperature_c: np.ndarray
    motorstate: np.ndarray
    mode_machine: int
    waist_q_rad: np.ndarray
    imu_quaternion_wxyz: np.ndarray
    tick_ms: int = 0
    motor_error_since_s: float = float("nan")

    @property
    def casing_c(self) -> np.ndarray:
        return self.temperature_c[:, 0]

    @property
    def winding_c(self) -> np.ndarray:
        return self.temperature_c[:, 1]

    @property
    def tilt_rad(self) -> float:
        """Pelvis tilt from the vertical [rad] (:func:`tilt_from_quaternion_wxyz`)."""
        return tilt_from_quaternion_wxyz(self.imu_quaternion_wxyz)
