"""Layout of the unitree_hg low-level messages (G1) on the wire: protocol constants and
topics, the zenoh-bridge-dds key expressions, the CDR bodies of ``LowCmd_`` and
``LowState_`` as structured dtypes (and the left-arm fast path's), the C struct of
``LowCmd_`` and its CRC.

Source of every layout and constant: ``/work/shared/reference/README.md``, section
"unitree_hg low-level protocol (G1)". The CDR rules are in :mod:`robot_link.cdr`.
Consequence of them: the first ``MotorCmd_``/``MotorState_`` of an array is packed
tighter than the following ones (its ``mode`` byte follows the previous field directly),
so the per-motor ``mode`` bytes are not equally spaced and are addressed by precomputed
offsets. The CRC of ``LowCmd_`` is *not* computed over the CDR bytes but over the C
struct of the message (natural C alignment, :data:`LOW_CMD_C_DTYPE`, :func:`low_cmd_crc`).
"""

from __future__ import annotations

from typing import Callable

import crcmod
import numpy as np

from robot_link.cdr import ENCAPSULATION_HEADER_CDR_LE, HEADER_SIZE_BYTES, CodecError, struct_dtype

# --------------------------------------------------------------------------------------
# Protocol constants (reference README, "unitree_hg low-level protocol (G1)")
# --------------------------------------------------------------------------------------

#: Number of motor slots in LowCmd_.motor_cmd and LowState_.motor_state (IDL: [35]).
NUM_MOTORS = 35
#: Motor indices of the left arm: shoulder pitch, roll, yaw, elbow, wrist roll, pitch, yaw.
LEFT_ARM_MOTOR_INDICES: tuple[int, ...] = (15, 16, 17, 18, 19, 20, 21)
#: Joint names in the order of :data:`LEFT_ARM_MOTOR_INDICES`.
LEFT_ARM_JOINT_NAMES: tuple[str, ...] = (
    "left_shoulder_pitch",
    "left_shoulder_roll",
    "left_shoulder_yaw",
    "left_elbow",
    "left_wrist_roll",
    "left_wrist_pitch",
    "left_wrist_yaw",
)
#: On ``rt/arm_sdk`` the blend weight 0..1 goes in ``motor_cmd[29].q``.
ARM_SDK_WEIGHT_INDEX = 29
#: ``mode_machine`` value of the 29-DOF G1 (copied from the robot's LowState).
MODE_MACHINE_29DOF = 5
#: ``mode_pr`` value selecting pitch/roll (PR) ankle/wrist mode.
MODE_PR_PR = 0

#: DDS topics, identical to the Zenoh key expressions without partition/scope.
TOPIC_LOWSTATE = "rt/lowstate"
TOPIC_LOWCMD = "rt/lowcmd"
TOPIC_ARM_SDK = "rt/arm_sdk"

#: CRC-32/MPEG-2 parameters (README): polynomial 0x04C11DB7 (crcmod wants the x^32 bit
#: as well), init 0xFFFFFFFF, no reflection, no final XOR.
CRC32_MPEG2_POLY = 0x04C11DB7
CRC32_MPEG2_INIT = 0xFFFFFFFF

_LE = "<"


def key_expr(topic: str, *, partition: str | None = None, scope: str | None = None) -> str:
    """Zenoh key expression under which zenoh-bridge-dds exposes DDS topic ``topic``.

    README: topic ``T`` maps to ``T``; with a DDS partition ``P`` to ``P/T``; with
    ``--scope S`` to ``S/T``. With both, the scope prefixes the partitioned key: ``S/P/T``.

    Raises:
        KeyExprError: an empty part, or a part that starts/ends with ``/``.
    """
    parts = []
    for name, value in (("scope", scope), ("partition", partition), ("topic", topic)):
        if value is None and name != "topic":
            continue
        if not isinstance(value, str) or not value or value.startswith("/") or value.endswith("/"):
            raise KeyExprError(name, value)
        parts.append(value)
    return "/".join(parts)


class KeyExprError(CodecError, ValueError):
    """A part of a key expression is empty or has a leading/trailing ``/``."""

    def __init__(self, part: str, value: object) -> None:
        self.part, self.value = part, value
        super().__init__(f"invalid key expression {part}: {value!r}")


# --------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------

# ---- LowCmd_, CDR -------------------------------------------------------------------
# Body offsets. mode_pr @0, mode_machine @1, motor_cmd[0].mode @2 (u8, no padding),
# motor_cmd[0].q @4 (pad 1). Motor i >= 1 starts with its mode at 28 i (the previous
# motor ends 4-aligned), its floats follow at 28 i + 4 after 3 bytes of padding.
# So the float/uint32 members of motor i sit at 28 i + {4, 8, ..., 24} for every i,
# i.e. a 28-byte stride from body offset 0; only the mode bytes are irregular.
_MOTOR_CMD_STRIDE_BYTES = 28
MOTOR_CMD_CDR_DTYPE = struct_dtype(
    [
        ("q", _LE + "f4", 4),
        ("dq", _LE + "f4", 8),
        ("tau", _LE + "f4", 12),
        ("kp", _LE + "f4", 16),
        ("kd", _LE + "f4", 20),
        ("reserve", _LE + "u4", 24),
    ],
    _MOTOR_CMD_STRIDE_BYTES,
)
#: Body offsets of motor_cmd[i].mode: 2 for i = 0, 28 i for i >= 1.
LOW_CMD_CDR_MODE_OFFSETS = np.array([2] + [_MOTOR_CMD_STRIDE_BYTES * i for i in range(1, NUM_MOTORS)], dtype=np.intp)
_LOW_CMD_CDR_RESERVE_OFFSET = _MOTOR_CMD_STRIDE_BYTES * NUM_MOTORS  # 980: end of motor 34
LOW_CMD_CDR_BODY_SIZE = _LOW_CMD_CDR_RESERVE_OFFSET + 4 * 4 + 4  # reserve[4] + crc = 1000
#: CDR body of LowCmd_ (the motor modes are not fields: see LOW_CMD_CDR_MODE_OFFSETS).
LOW_CMD_CDR_DTYPE = struct_dtype(
    [
        ("mode_pr", "u1", 0),
        ("mode_machine", "u1", 1),
        ("motor_cmd", (MOTOR_CMD_CDR_DTYPE, (NUM_MOTORS,)), 0),  # members at 4.., holes at 0..3
        ("reserve", (_LE + "u4", (4,)), _LOW_CMD_CDR_RESERVE_OFFSET),
        ("crc", _LE + "u4", _LOW_CMD_CDR_RESERVE_OFFSET + 16),
    ],
    LOW_CMD_CDR_BODY_SIZE,
)
LOW_CMD_PAYLOAD_SIZE = HEADER_SIZE_BYTES + LOW_CMD_CDR_BODY_SIZE  # 1004

# ---- LowCmd_, C struct (for the CRC) --------------------------------------------------
# Natural C alignment: mode_pr @0, mode_machine @1, 2 bytes padding, motor_cmd at 4
# (MotorCmd_ aligned to 4, sizeof 28: mode, 3 padding, 5 floats, uint32), reserve[4]
# at 984, crc at 1000; sizeof = 1004.
MOTOR_CMD_C_DTYPE = struct_dtype(
    [
        ("mode", "u1", 0),
        ("q", _LE + "f4", 4),
        ("dq", _LE + "f4", 8),
        ("tau", _LE + "f4", 12),
        ("kp", _LE + "f4", 16),
        ("kd", _LE + "f4", 20),
        ("reserve", _LE + "u4", 24),
    ],
    28,
)
LOW_CMD_C_SIZE = 4 + 28 * NUM_MOTORS + 16 + 4  # 1004
LOW_CMD_C_DTYPE = struct_dtype(
    [
        ("mode_pr", "u1", 0),
        ("mode_machine", "u1", 1),
        ("motor_cmd", (MOTOR_CMD_C_DTYPE, (NUM_MOTORS,)), 4),
        ("reserve", (_LE + "u4", (4,)), 4 + 28 * NUM_MOTORS),
        ("crc", _LE + "u4", LOW_CMD_C_SIZE - 4),
    ],
    LOW_CMD_C_SIZE,
)
#: Bytes covered by the CRC: the C struct without its trailing crc word (250 words).
LOW_CMD_CRC_SPAN_BYTES = LOW_CMD_C_SIZE - 4

# ---- LowState_, CDR -------------------------------------------------------------------
# version[2] @0, mode_pr @8, mode_machine @9, tick @12 (pad 2), imu_state @16:
# quaternion[4] @16, gyroscope[3] @32, accelerometer[3] @44, rpy[3] @56,
# temperature (i16) @68. motor_state[0].mode @70, its q @72 (pad 1). Every MotorState_
# after the first starts 4-aligned and is 56 bytes (mode, pad 3, q, dq, ddq, tau_est,
# temperature[2] i16, vol, sensor[2], motorstate, reserve[4]), so the members of motor i
# sit at 68 + 56 i + {4, 8, ...} for every i, and motor i >= 1 has its mode at 68 + 56 i.
_MOTOR_STATE_STRIDE_BYTES = 56
_MOTOR_STATE_BASE = 68
MOTOR_STATE_CDR_DTYPE = struct_dtype(
    [
        ("q", _LE + "f4", 4),
        ("dq", _LE + "f4", 8),
        ("ddq", _LE + "f4", 12),
        ("tau_est", _LE + "f4", 16),
        ("temperature", (_LE + "i2", (2,)), 20),
        ("vol", _LE + "f4", 24),
        ("sensor", (_LE + "u4", (2,)), 28),
        ("motorstate", _LE + "u4", 36),
        ("reserve", (_LE + "u4", (4,)), 40),
    ],
    _MOTOR_STATE_STRIDE_BYTES,
)
IMU_STATE_CDR_DTYPE = struct_dtype(
    [
        ("quaternion", (_LE + "f4", (4,)), 0),
        ("gyroscope", (_LE + "f4", (3,)), 16),
        ("accelerometer", (_LE + "f4", (3,)), 28),
        ("rpy", (_LE + "f4", (3,)), 40),
        ("temperature", _LE + "i2", 52),
    ],
    54,
)
#: Body offsets of motor_state[i].mode: 70 for i = 0, 68 + 56 i for i >= 1.
LOW_STATE_CDR_MODE_OFFSETS = np.array(
    [70] + [_MOTOR_STATE_BASE + _MOTOR_STATE_STRIDE_BYTES * i for i in range(1, NUM_MOTORS)], dtype=np.intp
)
_WIRELESS_OFFSET = _MOTOR_STATE_BASE + _MOTOR_STATE_STRIDE_BYTES * NUM_MOTORS  # 2028
LOW_STATE_CDR_BODY_SIZE = _WIRELESS_OFFSET + 40 + 16 + 4  # 2088
LOW_STATE_CDR_DTYPE = struct_dtype(
    [
        ("version", (_LE + "u4", (2,)), 0),
        ("mode_pr", "u1", 8),
        ("mode_machine", "u1", 9),
        ("tick", _LE + "u4", 12),
        ("imu_state", IMU_STATE_CDR_DTYPE, 16),
        ("motor_state", (MOTOR_STATE_CDR_DTYPE, (NUM_MOTORS,)), _MOTOR_STATE_BASE),
        ("wireless_remote", ("u1", (40,)), _WIRELESS_OFFSET),
        ("reserve", (_LE + "u4", (4,)), _WIRELESS_OFFSET + 40),
        ("crc", _LE + "u4", _WIRELESS_OFFSET + 56),
    ],
    LOW_STATE_CDR_BODY_SIZE,
)
LOW_STATE_PAYLOAD_SIZE = HEADER_SIZE_BYTES + LOW_STATE_CDR_BODY_SIZE  # 2092

# ---- Fast path: left arm of LowState_, addressed in the whole payload (header included)
ARM_FIRST_MOTOR = LEFT_ARM_MOTOR_INDICES[0]
ARM_N_MOTORS = len(LEFT_ARM_MOTOR_INDICES)
_ARM_MOTOR_DTYPE = struct_dtype(
    [("q", _LE + "f4", 4), ("dq", _LE + "f4", 8), ("tau_est", _LE + "f4", 16),
     ("temperature", (_LE + "i2", (2,)), 20), ("motorstate", _LE + "u4", 36)], _MOTOR_STATE_STRIDE_BYTES
)
#: Waist motors 12..14 (yaw, roll, pitch; reference README "waist 12-14"): only q.
WAIST_MOTOR_FIRST = 12
_WAIST_MOTOR_DTYPE = struct_dtype([("q", _LE + "f4", 4)], _MOTOR_STATE_STRIDE_BYTES)
ARM_STATE_PAYLOAD_DTYPE = struct_dtype(
    [
        ("mode_machine", "u1", HEADER_SIZE_BYTES + 9),
        ("tick", _LE + "u4", HEADER_SIZE_BYTES + 12),
        ("imu_quaternion", (_LE + "f4", (4,)), HEADER_SIZE_BYTES + 16),
        (
            "waist",
            (_WAIST_MOTOR_DTYPE, (3,)),
            HEADER_SIZE_BYTES + _MOTOR_STATE_BASE + _MOTOR_STATE_STRIDE_BYTES * WAIST_MOTOR_FIRST,
        ),
        (
            "arm",
            (_ARM_MOTOR_DTYPE, (ARM_N_MOTORS,)),
            HEADER_SIZE_BYTES + _MOTOR_STATE_BASE + _MOTOR_STATE_STRIDE_BYTES * ARM_FIRST_MOTOR,
        ),
    ],
    LOW_STATE_PAYLOAD_SIZE,
)


# --------------------------------------------------------------------------------------
# CRC
# --------------------------------------------------------------------------------------

#: CRC-32/MPEG-2 over a byte string (crcmod C extension; its poly includes the x^32 bit).
crc32_mpeg2: Callable[[bytes], int] = crcmod.mkCrcFun(
    (1 << 32) | CRC32_MPEG2_POLY, initCrc=CRC32_MPEG2_INIT, rev=False, xorOut=0
)


def crc32_core_words(le_words: bytes | np.ndarray) -> int:
    """Unitree ``crc32_core`` over little-endian 32-bit words, each fed MSB first.

    Equivalent to CRC-32/MPEG-2 over the words re-serialised big-endian.
    """
    words = np.frombuffer(le_words, dtype="<u4") if not isinstance(le_words, np.ndarray) else le_words
    return crc32_mpeg2(words.astype(">u4").tobytes())


def low_cmd_crc(c_struct: bytes | np.ndarray) -> int:
    """CRC of a LowCmd_ from its C struct bytes (:data:`LOW_CMD_C_DTYPE`, crc word excluded)."""
    if isinstance(c_struct, np.ndarray):
        raw = np.ascontiguousarray(c_struct).reshape(-1).view(np.uint8)
    else:
        raw = np.frombuffer(c_struct, np.uint8)
    return crc32_core_words(raw[:LOW_CMD_CRC_SPAN_BYTES].view("<u4"))


#: First two bytes of a LowState_ payload the fast path accepts (CDR little-endian).
ARM_PAYLOAD_PREFIX = ENCAPSULATION_HEADER_CDR_LE[:2]
