"""Codec of the unitree_hg low-level messages (G1): ``LowCmd_`` and ``LowState_``.

Source of every layout and constant: ``/work/shared/reference/README.md``, section
"unitree_hg low-level protocol (G1)" (IDL of the Unitree SDK, topics, motor indices,
CRC definition, zenoh-bridge-dds key mapping and payload framing).

Wire format (what zenoh-bridge-dds forwards): a 4-byte encapsulation header
``00 01 00 00`` (CDR, little-endian) followed by the CDR body. CDR (XCDR1) rules used
here: every primitive is aligned to its own size *relative to the start of the body*
(the byte after the header); a struct adds no padding of its own; an array of structs
is the structs back to back, each member aligned by the rule above. Consequence: the
first ``MotorCmd_``/``MotorState_`` of an array is packed tighter than the following
ones (its ``mode`` byte follows the previous field directly), so the per-motor ``mode``
bytes are not equally spaced and are addressed by precomputed offsets.

The CRC of ``LowCmd_`` is *not* computed over these bytes but over the C struct of the
message (natural C alignment), see :data:`LOW_CMD_C_DTYPE` and :func:`low_cmd_crc`.

Layout sizes (derived below, checked in ``tests/test_hg_codec.py``):

==========================  ===========
``LowCmd_``  CDR body        1000 bytes  (payload 1004 with header)
``LowCmd_``  C struct        1004 bytes  (CRC over the first 1000 = 250 words)
``LowState_`` CDR body       2088 bytes  (payload 2092 with header)
==========================  ===========

Functional core: encoders/decoders are pure functions of their inputs; decoded arrays
are copies (they do not alias the received buffer).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, TypeVar

import crcmod
import numpy as np

_T = TypeVar("_T")
_M = TypeVar("_M")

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

#: Encapsulation header of a little-endian plain-CDR sample: representation id 0x0001
#: (CDR_LE) and two option bytes.
ENCAPSULATION_HEADER_CDR_LE = b"\x00\x01\x00\x00"
HEADER_SIZE_BYTES = 4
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


# --------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------


class CodecError(Exception):
    """Base class of every error this codec raises on bad input."""


class MalformedPayload(CodecError):
    """A payload that cannot be a serialized message of the expected type.

    Attributes:
        reason: what is wrong (short text).
        length: length of the payload in bytes (-1 when it is not bytes-like).
    """

    def __init__(self, reason: str, length: int) -> None:
        self.reason, self.length = reason, length
        super().__init__(f"malformed payload ({length} bytes): {reason}")


class CrcMismatch(CodecError):
    """The ``crc`` field of a LowCmd_ does not match the CRC of its C struct.

    Attributes:
        expected: CRC-32/MPEG-2 computed over the message's C struct.
        got: the value carried in the message's ``crc`` field.
    """

    def __init__(self, expected: int, got: int) -> None:
        self.expected, self.got = expected, got
        super().__init__(f"LowCmd_ CRC mismatch: computed 0x{expected:08X}, message carries 0x{got:08X}")


class FieldShapeError(CodecError, ValueError):
    """A message field has the wrong shape or a value outside its wire type's range.

    Attributes:
        field: name of the field.
        expected: expected shape (or range description).
        got: the shape (or offending value) received.
    """

    def __init__(self, field: str, expected: object, got: object) -> None:
        self.field, self.expected, self.got = field, expected, got
        super().__init__(f"field {field!r}: expected {expected}, got {got}")


class KeyExprError(CodecError, ValueError):
    """A part of a key expression is empty or has a leading/trailing ``/``."""

    def __init__(self, part: str, value: object) -> None:
        self.part, self.value = part, value
        super().__init__(f"invalid key expression {part}: {value!r}")


# --------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------


def _struct(fields: list[tuple[str, object, int]], itemsize: int) -> np.dtype:
    """Structured dtype from (name, format, byte offset) triples and a total size."""
    names, formats, offsets = zip(*fields)
    return np.dtype(
        {"names": list(names), "formats": list(formats), "offsets": list(offsets), "itemsize": itemsize}
    )


# ---- LowCmd_, CDR -------------------------------------------------------------------
# Body offsets. mode_pr @0, mode_machine @1, motor_cmd[0].mode @2 (u8, no padding),
# motor_cmd[0].q @4 (pad 1). Motor i >= 1 starts with its mode at 28 i (the previous
# motor ends 4-aligned), its floats follow at 28 i + 4 after 3 bytes of padding.
# So the float/uint32 members of motor i sit at 28 i + {4, 8, ..., 24} for every i,
# i.e. a 28-byte stride from body offset 0; only the mode bytes are irregular.
_MOTOR_CMD_STRIDE_BYTES = 28
MOTOR_CMD_CDR_DTYPE = _struct(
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
LOW_CMD_CDR_DTYPE = _struct(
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
MOTOR_CMD_C_DTYPE = _struct(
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
LOW_CMD_C_DTYPE = _struct(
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
MOTOR_STATE_CDR_DTYPE = _struct(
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
IMU_STATE_CDR_DTYPE = _struct(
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
LOW_STATE_CDR_DTYPE = _struct(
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
_ARM_FIRST = LEFT_ARM_MOTOR_INDICES[0]
_ARM_N = len(LEFT_ARM_MOTOR_INDICES)
_ARM_MOTOR_DTYPE = _struct(
    [("q", _LE + "f4", 4), ("dq", _LE + "f4", 8), ("tau_est", _LE + "f4", 16),
     ("temperature", (_LE + "i2", (2,)), 20), ("motorstate", _LE + "u4", 36)], _MOTOR_STATE_STRIDE_BYTES
)
#: Waist motors 12..14 (yaw, roll, pitch; reference README "waist 12-14"): only q.
WAIST_MOTOR_FIRST = 12
_WAIST_MOTOR_DTYPE = _struct([("q", _LE + "f4", 4)], _MOTOR_STATE_STRIDE_BYTES)
ARM_STATE_PAYLOAD_DTYPE = _struct(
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
            (_ARM_MOTOR_DTYPE, (_ARM_N,)),
            HEADER_SIZE_BYTES + _MOTOR_STATE_BASE + _MOTOR_STATE_STRIDE_BYTES * _ARM_FIRST,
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


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------


def _field(name: str, value: object, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a C-contiguous array of the wire ``dtype`` and ``shape``.

    Integer values outside the wire type's range are rejected rather than wrapped.

    Raises:
        FieldShapeError: wrong shape or out-of-range integer.
    """
    arr = np.asarray(value)
    if arr.shape != shape:
        raise FieldShapeError(name, shape, arr.shape)
    target = np.dtype(dtype)
    if target.kind in "ui" and arr.size:
        if arr.dtype.kind not in "uib":
            raise FieldShapeError(name, f"integers ({target})", arr.dtype)
        info = np.iinfo(target)
        lo, hi = int(arr.min()), int(arr.max())
        if lo < info.min or hi > info.max:
            raise FieldShapeError(name, f"values in [{info.min}, {info.max}]", (lo, hi))
    return np.asarray(arr, dtype=target, order="C")


def _scalar(name: str, value: object, dtype: str) -> int:
    return int(_field(name, value, dtype, ()))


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
        s(self, "mode_pr", _scalar("mode_pr", self.mode_pr, "u1"))
        s(self, "mode_machine", _scalar("mode_machine", self.mode_machine, "u1"))
        s(self, "motor_mode", _field("motor_mode", self.motor_mode, "u1", n).copy())
        for name in ("q_rad", "dq_rad_s", "tau_nm", "kp_nm_per_rad", "kd_nm_s_per_rad"):
            s(self, name, _field(name, getattr(self, name), "<f4", n).copy())
        s(self, "motor_reserve", _field("motor_reserve", self.motor_reserve, "<u4", n).copy())
        s(self, "reserve", _field("reserve", self.reserve, "<u4", (4,)).copy())
        s(self, "crc", _scalar("crc", self.crc, "<u4"))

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
    arm = (_ARM_N,)
    cmd.motor_mode[idx] = _scalar("motor_mode", motor_mode, "u1")
    cmd.q_rad[idx] = _field("q_rad", q_rad, "<f4", arm)
    cmd.dq_rad_s[idx] = _field("dq_rad_s", dq_rad_s, "<f4", arm)
    cmd.tau_nm[idx] = _field("tau_nm", tau_nm, "<f4", arm)
    cmd.kp_nm_per_rad[idx] = _field("kp_nm_per_rad", kp_nm_per_rad, "<f4", arm)
    cmd.kd_nm_s_per_rad[idx] = _field("kd_nm_s_per_rad", kd_nm_s_per_rad, "<f4", arm)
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
        s(self, "quaternion_wxyz", _field("quaternion_wxyz", self.quaternion_wxyz, "<f4", (4,)).copy())
        for name in ("gyroscope_rad_s", "accelerometer_m_s2", "rpy_rad"):
            s(self, name, _field(name, getattr(self, name), "<f4", (3,)).copy())
        s(self, "temperature_c", _scalar("temperature_c", self.temperature_c, "<i2"))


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
        s(self, "version", _field("version", self.version, "<u4", (2,)).copy())
        s(self, "mode_pr", _scalar("mode_pr", self.mode_pr, "u1"))
        s(self, "mode_machine", _scalar("mode_machine", self.mode_machine, "u1"))
        s(self, "tick_ms", _scalar("tick_ms", self.tick_ms, "<u4"))
        if not isinstance(self.imu, ImuState):
            raise FieldShapeError("imu", "ImuState", type(self.imu).__name__)
        s(self, "motor_mode", _field("motor_mode", self.motor_mode, "u1", n).copy())
        for name in ("q_rad", "dq_rad_s", "ddq_rad_s2", "tau_est_nm", "vol_v"):
            s(self, name, _field(name, getattr(self, name), "<f4", n).copy())
        s(self, "motor_temperature_c", _field("motor_temperature_c", self.motor_temperature_c, "<i2", (NUM_MOTORS, 2)).copy())
        s(self, "sensor", _field("sensor", self.sensor, "<u4", (NUM_MOTORS, 2)).copy())
        s(self, "motorstate", _field("motorstate", self.motorstate, "<u4", n).copy())
        s(self, "motor_reserve", _field("motor_reserve", self.motor_reserve, "<u4", (NUM_MOTORS, 4)).copy())
        s(self, "wireless_remote", _field("wireless_remote", self.wireless_remote, "u1", (40,)).copy())
        s(self, "reserve", _field("reserve", self.reserve, "<u4", (4,)).copy())
        s(self, "crc", _scalar("crc", self.crc, "<u4"))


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


# --------------------------------------------------------------------------------------
# Encoding / decoding
# --------------------------------------------------------------------------------------


def _trusted(cls: type[_M], **values: object) -> _M:
    """Instance of dataclass ``cls`` built without ``__post_init__`` validation.

    Only for decoders: the values come from the wire layout, so shapes, dtypes and
    ranges hold by construction; arrays must already be owned copies.
    """
    obj = object.__new__(cls)
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    return obj


def _body(payload: object, body_size: int, what: str) -> np.ndarray:
    """Validated uint8 view of the CDR body of ``payload``.

    Raises:
        MalformedPayload: not bytes-like, too short for a header, wrong representation
            identifier, or a length other than header + ``body_size``.
    """
    try:
        raw = np.frombuffer(payload, dtype=np.uint8)  # type: ignore[call-overload]
    except (TypeError, ValueError, BufferError):
        raise MalformedPayload(f"{what}: not a bytes-like object ({type(payload).__name__})", -1) from None
    n = raw.shape[0]
    if n < HEADER_SIZE_BYTES:
        raise MalformedPayload(f"{what}: shorter than the {HEADER_SIZE_BYTES}-byte encapsulation header", n)
    # Representation identifier 00 01 = CDR_LE; the two option bytes are ignored on
    # reception (DDS-XTypes 7.6.3.1.2), written as 00 00.
    if raw[0] != 0x00 or raw[1] != 0x01:
        raise MalformedPayload(
            f"{what}: encapsulation header {bytes(raw[:4]).hex(' ')} is not CDR little-endian (00 01 ..)", n
        )
    if n != HEADER_SIZE_BYTES + body_size:
        raise MalformedPayload(f"{what}: expected {HEADER_SIZE_BYTES + body_size} bytes", n)
    return raw[HEADER_SIZE_BYTES:]


def _fill_low_cmd(view, cmd: LowCmd) -> None:
    """Write ``cmd``'s fields (all but the per-motor mode and the crc) into a structured
    view of either layout (CDR or C struct): one list of fields for both."""
    view["mode_pr"] = cmd.mode_pr
    view["mode_machine"] = cmd.mode_machine
    m = view["motor_cmd"]
    m["q"] = cmd.q_rad
    m["dq"] = cmd.dq_rad_s
    m["tau"] = cmd.tau_nm
    m["kp"] = cmd.kp_nm_per_rad
    m["kd"] = cmd.kd_nm_s_per_rad
    m["reserve"] = cmd.motor_reserve
    view["reserve"] = cmd.reserve


def pack_low_cmd_c_struct(cmd: LowCmd, crc: int = 0) -> np.ndarray:
    """The C struct of ``cmd`` (:data:`LOW_CMD_C_DTYPE`, zero padding), with ``crc``."""
    c = np.zeros((), dtype=LOW_CMD_C_DTYPE)
    _fill_low_cmd(c, cmd)
    c["motor_cmd"]["mode"] = cmd.motor_mode
    c["crc"] = crc
    return c


def compute_low_cmd_crc(cmd: LowCmd) -> int:
    """CRC-32/MPEG-2 of ``cmd``'s C struct (the value its ``crc`` field must carry)."""
    return low_cmd_crc(pack_low_cmd_c_struct(cmd))


def encode_low_cmd(cmd: LowCmd) -> bytes:
    """Payload (header + CDR body, 1004 bytes) of ``cmd`` with its CRC filled in.

    ``cmd.crc`` is ignored; the CRC is computed over the C struct.
    """
    out = np.zeros(LOW_CMD_PAYLOAD_SIZE, dtype=np.uint8)
    out[:HEADER_SIZE_BYTES] = np.frombuffer(ENCAPSULATION_HEADER_CDR_LE, np.uint8)
    raw = out[HEADER_SIZE_BYTES:]
    b = raw.view(LOW_CMD_CDR_DTYPE)[0]
    _fill_low_cmd(b, cmd)
    raw[LOW_CMD_CDR_MODE_OFFSETS] = cmd.motor_mode  # CDR mode bytes are not evenly spaced
    b["crc"] = compute_low_cmd_crc(cmd)
    return out.tobytes()


def decode_low_cmd(payload: bytes, *, verify_crc: bool = True) -> LowCmd:
    """LowCmd from a payload (emulator side).

    Raises:
        MalformedPayload: see :func:`_body`.
        CrcMismatch: ``verify_crc`` and the carried CRC differs from the computed one.
    """
    raw = _body(payload, LOW_CMD_CDR_BODY_SIZE, "LowCmd_")
    b = raw.view(LOW_CMD_CDR_DTYPE)[0]
    m = b["motor_cmd"]
    cmd = _trusted(
        LowCmd,
        mode_pr=int(b["mode_pr"]),
        mode_machine=int(b["mode_machine"]),
        motor_mode=raw[LOW_CMD_CDR_MODE_OFFSETS],  # fancy indexing copies
        q_rad=m["q"].copy(),
        dq_rad_s=m["dq"].copy(),
        tau_nm=m["tau"].copy(),
        kp_nm_per_rad=m["kp"].copy(),
        kd_nm_s_per_rad=m["kd"].copy(),
        motor_reserve=m["reserve"].copy(),
        reserve=b["reserve"].copy(),
        crc=int(b["crc"]),
    )
    if verify_crc:
        expected = compute_low_cmd_crc(cmd)
        if expected != cmd.crc:
            raise CrcMismatch(expected, cmd.crc)
    return cmd


def encode_low_state(state: LowState) -> bytes:
    """Payload (header + CDR body, 2092 bytes) of ``state`` (emulator side).

    ``state.crc`` is written as given (the README defines no LowState_ CRC).
    """
    out = np.zeros(LOW_STATE_PAYLOAD_SIZE, dtype=np.uint8)
    out[:HEADER_SIZE_BYTES] = np.frombuffer(ENCAPSULATION_HEADER_CDR_LE, np.uint8)
    raw = out[HEADER_SIZE_BYTES:]
    b = raw.view(LOW_STATE_CDR_DTYPE)[0]
    b["version"] = state.version
    b["mode_pr"] = state.mode_pr
    b["mode_machine"] = state.mode_machine
    b["tick"] = state.tick_ms
    imu = b["imu_state"]
    imu["quaternion"] = state.imu.quaternion_wxyz
    imu["gyroscope"] = state.imu.gyroscope_rad_s
    imu["accelerometer"] = state.imu.accelerometer_m_s2
    imu["rpy"] = state.imu.rpy_rad
    imu["temperature"] = state.imu.temperature_c
    m = b["motor_state"]
    m["q"] = state.q_rad
    m["dq"] = state.dq_rad_s
    m["ddq"] = state.ddq_rad_s2
    m["tau_est"] = state.tau_est_nm
    m["temperature"] = state.motor_temperature_c
    m["vol"] = state.vol_v
    m["sensor"] = state.sensor
    m["motorstate"] = state.motorstate
    m["reserve"] = state.motor_reserve
    b["wireless_remote"] = state.wireless_remote
    b["reserve"] = state.reserve
    b["crc"] = state.crc
    # Mode bytes: motor 0's (body 70) lies in a hole of motor_state's first 56-byte
    # stride, motor i's in a hole of stride i-1; no field assignment above touches them.
    raw[LOW_STATE_CDR_MODE_OFFSETS] = state.motor_mode
    return out.tobytes()


def decode_low_state(payload: bytes) -> LowState:
    """Full LowState from a payload.

    Raises:
        MalformedPayload: see :func:`_body`.
    """
    raw = _body(payload, LOW_STATE_CDR_BODY_SIZE, "LowState_")
    b = raw.view(LOW_STATE_CDR_DTYPE)[0]
    imu = b["imu_state"]
    m = b["motor_state"]
    return _trusted(
        LowState,
        version=b["version"].copy(),
        mode_pr=int(b["mode_pr"]),
        mode_machine=int(b["mode_machine"]),
        tick_ms=int(b["tick"]),
        imu=_trusted(
            ImuState,
            quaternion_wxyz=imu["quaternion"].copy(),
            gyroscope_rad_s=imu["gyroscope"].copy(),
            accelerometer_m_s2=imu["accelerometer"].copy(),
            rpy_rad=imu["rpy"].copy(),
            temperature_c=int(imu["temperature"]),
        ),
        motor_mode=raw[LOW_STATE_CDR_MODE_OFFSETS],  # fancy indexing copies
        q_rad=m["q"].copy(),
        dq_rad_s=m["dq"].copy(),
        ddq_rad_s2=m["ddq"].copy(),
        tau_est_nm=m["tau_est"].copy(),
        motor_temperature_c=m["temperature"].copy(),
        vol_v=m["vol"].copy(),
        sensor=m["sensor"].copy(),
        motorstate=m["motorstate"].copy(),
        motor_reserve=m["reserve"].copy(),
        wireless_remote=b["wireless_remote"].copy(),
        reserve=b["reserve"].copy(),
        crc=int(b["crc"]),
    )


_ARM_PAYLOAD_PREFIX = ENCAPSULATION_HEADER_CDR_LE[:2]


def decode_arm_state(payload: bytes) -> ArmState:
    """Fast path: left-arm q, dq, tau_est, temperatures and motorstate, the waist q and the
    IMU quaternion (copies), tick and mode_machine.

    Same validation as :func:`decode_low_state`; reads only the bytes it needs.

    Raises:
        MalformedPayload: see :func:`_body`.
    """
    if not (
        type(payload) is bytes and len(payload) == LOW_STATE_PAYLOAD_SIZE and payload[:2] == _ARM_PAYLOAD_PREFIX
    ):
        # Slow path: other bytes-like types, or a bad payload (raises with the reason).
        _body(payload, LOW_STATE_CDR_BODY_SIZE, "LowState_")
    rec = np.frombuffer(payload, dtype=ARM_STATE_PAYLOAD_DTYPE)[0]
    arm = rec["arm"]
    return ArmState(
        q_rad=arm["q"].astype(np.float64),
        dq_rad_s=arm["dq"].astype(np.float64),
        tau_est_nm=arm["tau_est"].astype(np.float64),
        tick_ms=int(rec["tick"]),
        mode_machine=int(rec["mode_machine"]),
        temperature_c=arm["temperature"].astype(np.float64),
        motorstate=arm["motorstate"].astype(np.int64),
        waist_q_rad=rec["waist"]["q"].astype(np.float64),
        imu_quaternion_wxyz=rec["imu_quaternion"].astype(np.float64),
    )


# --------------------------------------------------------------------------------------
# Counting (non-raising) decoders
# --------------------------------------------------------------------------------------


@dataclass
class CodecStats:
    """Counters of one receive path (not synchronised: one decoding thread per instance).

    Attributes:
        received: payloads offered to a ``safe_decode_*`` helper.
        malformed: of those, rejected as :class:`MalformedPayload`.
        crc_errors: of those, rejected as :class:`CrcMismatch`.
        last_error: the most recent rejection, or None.
    """

    received: int = 0
    malformed: int = 0
    crc_errors: int = 0
    last_error: CodecError | None = None

    @property
    def ok(self) -> int:
        """Payloads decoded successfully."""
        return self.received - self.malformed - self.crc_errors

    def as_dict(self) -> dict[str, int]:
        return {"received": self.received, "malformed": self.malformed, "crc_errors": self.crc_errors}




def _safe(decode: Callable[[bytes], _T], payload: bytes, stats: CodecStats) -> _T | None:
    stats.received += 1
    try:
        return decode(payload)
    except MalformedPayload as exc:
        stats.malformed += 1
        stats.last_error = exc
    except CrcMismatch as exc:
        stats.crc_errors += 1
        stats.last_error = exc
    return None


def safe_decode_low_state(payload: bytes, stats: CodecStats) -> LowState | None:
    """:func:`decode_low_state`, or None with the failure counted in ``stats``."""
    return _safe(decode_low_state, payload, stats)


def safe_decode_arm_state(payload: bytes, stats: CodecStats) -> ArmState | None:
    """:func:`decode_arm_state`, or None with the failure counted in ``stats``."""
    return _safe(decode_arm_state, payload, stats)


def safe_decode_low_cmd(payload: bytes, stats: CodecStats) -> LowCmd | None:
    """:func:`decode_low_cmd` (CRC verified), or None with the failure counted in ``stats``."""
    return _safe(decode_low_cmd, payload, stats)
