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

Where the parts are: the CDR primitives and the codec's errors in :mod:`robot_link.cdr`,
the layouts, constants, topics and CRC in :mod:`robot_link.hg_layout`, the message
values in :mod:`robot_link.hg_messages`; this module encodes and decodes, and is the
codec's one import: it re-exports those names (``hg.LowCmd``, ``hg.TOPIC_LOWSTATE``, ...).
"""

from __future__ import annotations

import numpy as np

from robot_link.cdr import (  # noqa: F401  (re-exported: the codec's API)
    ENCAPSULATION_HEADER_CDR_LE,
    HEADER_SIZE_BYTES,
    CodecError,
    CodecStats,
    CrcMismatch,
    FieldShapeError,
    MalformedPayload,
    cdr_body,
    safe_decode,
    trusted,
)
from robot_link.hg_layout import (  # noqa: F401  (re-exported: the codec's API)
    ARM_SDK_WEIGHT_INDEX,
    ARM_STATE_PAYLOAD_DTYPE,
    ARM_PAYLOAD_PREFIX,
    CRC32_MPEG2_INIT,
    CRC32_MPEG2_POLY,
    IMU_STATE_CDR_DTYPE,
    LEFT_ARM_JOINT_NAMES,
    LEFT_ARM_MOTOR_INDICES,
    LOW_CMD_C_DTYPE,
    LOW_CMD_C_SIZE,
    LOW_CMD_CDR_BODY_SIZE,
    LOW_CMD_CDR_DTYPE,
    LOW_CMD_CDR_MODE_OFFSETS,
    LOW_CMD_CRC_SPAN_BYTES,
    LOW_CMD_PAYLOAD_SIZE,
    LOW_STATE_CDR_BODY_SIZE,
    LOW_STATE_CDR_DTYPE,
    LOW_STATE_CDR_MODE_OFFSETS,
    LOW_STATE_PAYLOAD_SIZE,
    MODE_MACHINE_29DOF,
    MODE_PR_PR,
    MOTOR_CMD_C_DTYPE,
    MOTOR_CMD_CDR_DTYPE,
    MOTOR_STATE_CDR_DTYPE,
    NUM_MOTORS,
    TOPIC_ARM_SDK,
    TOPIC_LOWCMD,
    TOPIC_LOWSTATE,
    WAIST_MOTOR_FIRST,
    KeyExprError,
    crc32_core_words,
    crc32_mpeg2,
    key_expr,
    low_cmd_crc,
)
from robot_link.hg_messages import ArmState, ImuState, LowCmd, LowState, MotorCmd, left_arm_command  # noqa: F401

# --------------------------------------------------------------------------------------
# Encoding / decoding
# --------------------------------------------------------------------------------------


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
        MalformedPayload: see :func:`cdr_body`.
        CrcMismatch: ``verify_crc`` and the carried CRC differs from the computed one.
    """
    raw = cdr_body(payload, LOW_CMD_CDR_BODY_SIZE, "LowCmd_")
    b = raw.view(LOW_CMD_CDR_DTYPE)[0]
    m = b["motor_cmd"]
    cmd = trusted(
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
        MalformedPayload: see :func:`cdr_body`.
    """
    raw = cdr_body(payload, LOW_STATE_CDR_BODY_SIZE, "LowState_")
    b = raw.view(LOW_STATE_CDR_DTYPE)[0]
    imu = b["imu_state"]
    m = b["motor_state"]
    return trusted(
        LowState,
        version=b["version"].copy(),
        mode_pr=int(b["mode_pr"]),
        mode_machine=int(b["mode_machine"]),
        tick_ms=int(b["tick"]),
        imu=trusted(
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


def decode_arm_state(payload: bytes) -> ArmState:
    """Fast path: left-arm q, dq, tau_est, temperatures and motorstate, the waist q and the
    IMU quaternion (copies), tick and mode_machine.

    Same validation as :func:`decode_low_state`; reads only the bytes it needs.

    Raises:
        MalformedPayload: see :func:`cdr_body`.
    """
    if not (
        type(payload) is bytes and len(payload) == LOW_STATE_PAYLOAD_SIZE and payload[:2] == ARM_PAYLOAD_PREFIX
    ):
        # Slow path: other bytes-like types, or a bad payload (raises with the reason).
        cdr_body(payload, LOW_STATE_CDR_BODY_SIZE, "LowState_")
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


def safe_decode_low_state(payload: bytes, stats: CodecStats) -> LowState | None:
    """:func:`decode_low_state`, or None with the failure counted in ``stats``."""
    return safe_decode(decode_low_state, payload, stats)


def safe_decode_arm_state(payload: bytes, stats: CodecStats) -> ArmState | None:
    """:func:`decode_arm_state`, or None with the failure counted in ``stats``."""
    return safe_decode(decode_arm_state, payload, stats)


def safe_decode_low_cmd(payload: bytes, stats: CodecStats) -> LowCmd | None:
    """:func:`decode_low_cmd` (CRC verified), or None with the failure counted in ``stats``."""
    return safe_decode(decode_low_cmd, payload, stats)
