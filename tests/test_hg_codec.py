"""Tests of robot_link.hg_codec against independent implementations.

Independent references used here:
- rosbags' CDR serializer (message definitions registered below from the IDL of the
  reference README, /work/shared/reference/README.md) for the CDR bytes;
- ``struct.pack`` of the C struct with natural alignment, plus a pure-Python
  CRC-32/MPEG-2 (bytewise, standard) and a pure-Python transcription of Unitree's
  word-wise ``crc32_core`` for the CRC.
"""

from __future__ import annotations

import ast
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from robot_link import hg_codec as h

N = h.NUM_MOTORS

# --------------------------------------------------------------------------------------
# Independent references
# --------------------------------------------------------------------------------------

_MSG_DEFS = {
    "unitree_hg/msg/MotorCmd": """
uint8 mode
float32 q
float32 dq
float32 tau
float32 kp
float32 kd
uint32 reserve
""",
    "unitree_hg/msg/LowCmd": """
uint8 mode_pr
uint8 mode_machine
unitree_hg/MotorCmd[35] motor_cmd
uint32[4] reserve
uint32 crc
""",
    "unitree_hg/msg/MotorState": """
uint8 mode
float32 q
float32 dq
float32 ddq
float32 tau_est
int16[2] temperature
float32 vol
uint32[2] sensor
uint32 motorstate
uint32[4] reserve
""",
    "unitree_hg/msg/IMUState": """
float32[4] quaternion
float32[3] gyroscope
float32[3] accelerometer
float32[3] rpy
int16 temperature
""",
    "unitree_hg/msg/LowState": """
uint32[2] version
uint8 mode_pr
uint8 mode_machine
uint32 tick
unitree_hg/IMUState imu_state
unitree_hg/MotorState[35] motor_state
uint8[40] wireless_remote
uint32[4] reserve
uint32 crc
""",
}


@pytest.fixture(scope="module")
def typestore():
    store = get_typestore(Stores.EMPTY)
    types = {}
    for name, text in _MSG_DEFS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def crc32_mpeg2_ref(data: bytes) -> int:
    """Bytewise CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, MSB first, no xorout)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) if crc & 0x80000000 else (crc << 1)
            crc &= 0xFFFFFFFF
    return crc


def crc32_core_ref(words: list[int]) -> int:
    """Transcription of Unitree's word-wise crc32_core (each 32-bit word MSB first)."""
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for word in words:
        bit = 1 << 31
        for _ in range(32):
            crc = ((crc << 1) & 0xFFFFFFFF) ^ poly if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
            if word & bit:
                crc ^= poly
            bit >>= 1
    return crc


#: C struct of LowCmd_ with natural alignment, without the crc word.
_C_FMT_NO_CRC = "<2B2x" + "B3x5fI" * N + "4I"


def pack_c_struct_ref(cmd: h.LowCmd) -> bytes:
    vals: list = [cmd.mode_pr, cmd.mode_machine]
    for i in range(N):
        vals += [
            int(cmd.motor_mode[i]),
            float(cmd.q_rad[i]),
            float(cmd.dq_rad_s[i]),
            float(cmd.tau_nm[i]),
            float(cmd.kp_nm_per_rad[i]),
            float(cmd.kd_nm_s_per_rad[i]),
            int(cmd.motor_reserve[i]),
        ]
    vals += [int(x) for x in cmd.reserve]
    return struct.pack(_C_FMT_NO_CRC, *vals)


def crc_ref(cmd: h.LowCmd) -> int:
    packed = pack_c_struct_ref(cmd)
    return crc32_core_ref(list(struct.unpack(f"<{len(packed) // 4}I", packed)))


# --------------------------------------------------------------------------------------
# Random messages
# --------------------------------------------------------------------------------------


def random_cmd(seed: int) -> h.LowCmd:
    rng = np.random.default_rng(seed)
    f = lambda: rng.normal(0, 3, N).astype(np.float32)  # noqa: E731
    return h.LowCmd(
        mode_pr=int(rng.integers(0, 256)),
        mode_machine=int(rng.integers(0, 256)),
        motor_mode=rng.integers(1, 256, N),  # nonzero: a misplaced mode byte shows
        q_rad=f(),
        dq_rad_s=f(),
        tau_nm=f(),
        kp_nm_per_rad=np.abs(f()) * 20,
        kd_nm_s_per_rad=np.abs(f()),
        motor_reserve=rng.integers(0, 2**32, N, dtype=np.uint64),
        reserve=rng.integers(0, 2**32, 4, dtype=np.uint64),
    )


def random_state(seed: int) -> h.LowState:
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(0, 3, s).astype(np.float32)  # noqa: E731
    u32 = lambda *s: rng.integers(0, 2**32, s, dtype=np.uint64)  # noqa: E731
    return h.LowState(
        version=u32(2),
        mode_pr=int(rng.integers(0, 256)),
        mode_machine=h.MODE_MACHINE_29DOF,
        tick_ms=int(rng.integers(0, 2**32)),
        imu=h.ImuState(
            quaternion_wxyz=f(4),
            gyroscope_rad_s=f(3),
            accelerometer_m_s2=f(3),
            rpy_rad=f(3),
            temperature_c=-1,  # 0xFFFF next to motor 0's mode byte
        ),
        motor_mode=rng.integers(1, 256, N),
        q_rad=f(N),
        dq_rad_s=f(N),
        ddq_rad_s2=f(N),
        tau_est_nm=f(N),
        motor_temperature_c=rng.integers(-(2**15), 2**15, (N, 2)),
        vol_v=f(N),
        sensor=u32(N, 2),
        motorstate=u32(N),
        motor_reserve=u32(N, 4),
        wireless_remote=rng.integers(0, 256, 40),
        reserve=u32(4),
        crc=int(rng.integers(0, 2**32)),
    )


def rosbags_cmd(store, cmd: h.LowCmd, crc: int):
    MotorCmd = store.types["unitree_hg/msg/MotorCmd"]
    LowCmd = store.types["unitree_hg/msg/LowCmd"]
    motors = [
        MotorCmd(
            mode=int(cmd.motor_mode[i]),
            q=float(cmd.q_rad[i]),
            dq=float(cmd.dq_rad_s[i]),
            tau=float(cmd.tau_nm[i]),
            kp=float(cmd.kp_nm_per_rad[i]),
            kd=float(cmd.kd_nm_s_per_rad[i]),
            reserve=int(cmd.motor_reserve[i]),
        )
        for i in range(N)
    ]
    return LowCmd(
        mode_pr=cmd.mode_pr,
        mode_machine=cmd.mode_machine,
        motor_cmd=motors,
        reserve=cmd.reserve.astype(np.uint32),
        crc=crc,
    )


def rosbags_state(store, s: h.LowState):
    T = store.types
    motors = [
        T["unitree_hg/msg/MotorState"](
            mode=int(s.motor_mode[i]),
            q=float(s.q_rad[i]),
            dq=float(s.dq_rad_s[i]),
            ddq=float(s.ddq_rad_s2[i]),
            tau_est=float(s.tau_est_nm[i]),
            temperature=s.motor_temperature_c[i].astype(np.int16),
            vol=float(s.vol_v[i]),
            sensor=s.sensor[i].astype(np.uint32),
            motorstate=int(s.motorstate[i]),
            reserve=s.motor_reserve[i].astype(np.uint32),
        )
        for i in range(N)
    ]
    imu = T["unitree_hg/msg/IMUState"](
        quaternion=s.imu.quaternion_wxyz,
        gyroscope=s.imu.gyroscope_rad_s,
        accelerometer=s.imu.accelerometer_m_s2,
        rpy=s.imu.rpy_rad,
        temperature=s.imu.temperature_c,
    )
    return T["unitree_hg/msg/LowState"](
        version=s.version,
        mode_pr=s.mode_pr,
        mode_machine=s.mode_machine,
        tick=s.tick_ms,
        imu_state=imu,
        motor_state=motors,
        wireless_remote=s.wireless_remote,
        reserve=s.reserve,
        crc=s.crc,
    )


def assert_state_equal(a: h.LowState, b: h.LowState) -> None:
    for name in (
        "version", "motor_mode", "q_rad", "dq_rad_s", "ddq_rad_s2", "tau_est_nm",
        "motor_temperature_c", "vol_v", "sensor", "motorstate", "motor_reserve",
        "wireless_remote", "reserve",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("quaternion_wxyz", "gyroscope_rad_s", "accelerometer_m_s2", "rpy_rad"):
        np.testing.assert_array_equal(getattr(a.imu, name), getattr(b.imu, name), err_msg=name)
    assert (a.mode_pr, a.mode_machine, a.tick_ms, a.imu.temperature_c, a.crc) == (
        b.mode_pr, b.mode_machine, b.tick_ms, b.imu.temperature_c, b.crc,
    )


def assert_cmd_equal(a: h.LowCmd, b: h.LowCmd) -> None:
    for name in ("motor_mode", "q_rad", "dq_rad_s", "tau_nm", "kp_nm_per_rad", "kd_nm_s_per_rad",
                 "motor_reserve", "reserve"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.mode_pr, a.mode_machine) == (b.mode_pr, b.mode_machine)


# --------------------------------------------------------------------------------------
# Sizes and layout
# --------------------------------------------------------------------------------------


def test_sizes():
    assert h.LOW_CMD_CDR_BODY_SIZE == h.LOW_CMD_CDR_DTYPE.itemsize == 1000
    assert h.LOW_CMD_PAYLOAD_SIZE == 1004
    assert h.LOW_CMD_C_SIZE == h.LOW_CMD_C_DTYPE.itemsize == struct.calcsize(_C_FMT_NO_CRC + "I") == 1004
    assert h.LOW_CMD_CRC_SPAN_BYTES == 1000 == 250 * 4
    assert h.LOW_STATE_CDR_BODY_SIZE == h.LOW_STATE_CDR_DTYPE.itemsize == 2088
    assert h.LOW_STATE_PAYLOAD_SIZE == h.ARM_STATE_PAYLOAD_DTYPE.itemsize == 2092
    # CDR offsets worked out by hand (module docstring / layout comments).
    assert list(h.LOW_CMD_CDR_MODE_OFFSETS[:3]) == [2, 28, 56]
    assert list(h.LOW_STATE_CDR_MODE_OFFSETS[:3]) == [70, 124, 180]
    assert h.LOW_CMD_CDR_DTYPE.fields["crc"][1] == 996
    assert h.LOW_STATE_CDR_DTYPE.fields["tick"][1] == 12
    assert h.LOW_STATE_CDR_DTYPE.fields["wireless_remote"][1] == 2028


def test_rosbags_sizes_agree(typestore):
    zero_cmd = rosbags_cmd(typestore, h.LowCmd(), 0)
    zero_state = rosbags_state(typestore, h.LowState())
    assert len(typestore.serialize_cdr(zero_cmd, "unitree_hg/msg/LowCmd")) == h.LOW_CMD_PAYLOAD_SIZE
    assert len(typestore.serialize_cdr(zero_state, "unitree_hg/msg/LowState")) == h.LOW_STATE_PAYLOAD_SIZE


def test_constants():
    assert h.LEFT_ARM_MOTOR_INDICES == (15, 16, 17, 18, 19, 20, 21)
    assert h.ARM_SDK_WEIGHT_INDEX == 29
    assert h.MODE_MACHINE_29DOF == 5
    assert (h.TOPIC_LOWSTATE, h.TOPIC_LOWCMD, h.TOPIC_ARM_SDK) == ("rt/lowstate", "rt/lowcmd", "rt/arm_sdk")
    assert h.ENCAPSULATION_HEADER_CDR_LE == b"\x00\x01\x00\x00"


def test_key_expr():
    assert h.key_expr(h.TOPIC_LOWSTATE) == "rt/lowstate"
    assert h.key_expr(h.TOPIC_LOWCMD, partition="g1") == "g1/rt/lowcmd"
    assert h.key_expr(h.TOPIC_ARM_SDK, scope="lab/robot1") == "lab/robot1/rt/arm_sdk"
    assert h.key_expr(h.TOPIC_LOWSTATE, partition="p", scope="s") == "s/p/rt/lowstate"
    for bad in ({"scope": ""}, {"partition": "/p"}, {"scope": "s/"}):
        with pytest.raises(h.KeyExprError):
            h.key_expr(h.TOPIC_LOWSTATE, **bad)


# --------------------------------------------------------------------------------------
# CRC
# --------------------------------------------------------------------------------------


def test_crc_known_vector():
    assert crc32_mpeg2_ref(b"123456789") == 0x0376E6E7
    assert h.crc32_mpeg2(b"123456789") == 0x0376E6E7


@pytest.mark.parametrize("seed", [0, 1])
def test_crc_matches_independent_references(seed):
    cmd = random_cmd(seed)
    packed = pack_c_struct_ref(cmd)
    # Our C struct equals struct.pack's, padding included.
    assert h.pack_low_cmd_c_struct(cmd).tobytes()[: h.LOW_CMD_CRC_SPAN_BYTES] == packed
    words = struct.unpack("<250I", packed)
    big_endian = struct.pack(">250I", *words)
    expected = crc32_core_ref(list(words))
    assert crc32_mpeg2_ref(big_endian) == expected  # word-wise == bytewise on BE words
    assert h.crc32_mpeg2(big_endian) == expected  # crcmod
    assert h.compute_low_cmd_crc(cmd) == expected
    assert h.low_cmd_crc(packed) == expected


def test_crc_is_not_cdr_crc():
    cmd = random_cmd(3)
    body = h.encode_low_cmd(cmd)[4:]
    words = struct.unpack("<250I", body)
    assert crc32_core_ref(list(words[:-1])) != h.compute_low_cmd_crc(cmd)


# --------------------------------------------------------------------------------------
# Byte-for-byte against rosbags
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_cmd_bytes_match_rosbags(typestore, seed):
    cmd = random_cmd(seed)
    ours = h.encode_low_cmd(cmd)
    theirs = bytes(typestore.serialize_cdr(rosbags_cmd(typestore, cmd, crc_ref(cmd)), "unitree_hg/msg/LowCmd"))
    assert theirs[:4] == h.ENCAPSULATION_HEADER_CDR_LE
    assert ours == theirs
    # And rosbags reads ours back.
    back = typestore.deserialize_cdr(ours, "unitree_hg/msg/LowCmd")
    assert back.crc == crc_ref(cmd)
    assert [m.mode for m in back.motor_cmd] == [int(x) for x in cmd.motor_mode]
    np.testing.assert_array_equal([m.q for m in back.motor_cmd], cmd.q_rad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_state_bytes_match_rosbags(typestore, seed):
    state = random_state(seed)
    ours = h.encode_low_state(state)
    theirs = bytes(typestore.serialize_cdr(rosbags_state(typestore, state), "unitree_hg/msg/LowState"))
    assert ours == theirs
    assert_state_equal(h.decode_low_state(theirs), state)


def test_decode_rosbags_low_cmd(typestore):
    cmd = random_cmd(7)
    payload = bytes(typestore.serialize_cdr(rosbags_cmd(typestore, cmd, crc_ref(cmd)), "unitree_hg/msg/LowCmd"))
    got = h.decode_low_cmd(payload)
    assert_cmd_equal(got, cmd)
    assert got.crc == crc_ref(cmd)


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 5])
def test_round_trips(seed):
    cmd = random_cmd(seed)
    assert_cmd_equal(h.decode_low_cmd(h.encode_low_cmd(cmd)), cmd)
    state = random_state(seed)
    payload = h.encode_low_state(state)
    decoded = h.decode_low_state(payload)
    assert_state_equal(decoded, state)
    assert h.encode_low_state(decoded) == payload
    # Inputs other than bytes are accepted.
    assert_state_equal(h.decode_low_state(bytearray(payload)), state)
    assert_state_equal(h.decode_low_state(memoryview(payload)), state)


def test_decoded_arrays_are_owned_copies():
    payload = bytearray(h.encode_low_state(random_state(1)))
    s = h.decode_low_state(payload)
    a = h.decode_arm_state(bytes(payload))
    q0 = s.q_rad.copy()
    payload[4:] = bytes(len(payload) - 4)
    np.testing.assert_array_equal(s.q_rad, q0)
    a.q_rad[:] = 0  # writable, does not touch anything shared
    assert s.q_rad.flags.writeable


def test_arm_state_fast_path():
    state = random_state(11)
    payload = h.encode_low_state(state)
    arm = h.decode_arm_state(payload)
    idx = list(h.LEFT_ARM_MOTOR_INDICES)
    for got, want in ((arm.q_rad, state.q_rad), (arm.dq_rad_s, state.dq_rad_s), (arm.tau_est_nm, state.tau_est_nm)):
        assert got.shape == (7,) and got.dtype == np.float64
        np.testing.assert_array_equal(got, want[idx].astype(np.float64))
    assert arm.tick_ms == state.tick_ms
    assert arm.mode_machine == state.mode_machine == 5
    np.testing.assert_array_equal(h.decode_arm_state(bytearray(payload)).q_rad, arm.q_rad)


def test_left_arm_command():
    q = np.linspace(-1, 1, 7)
    cmd = h.left_arm_command(q, np.zeros(7), np.ones(7), np.full(7, 40.0), np.full(7, 2.0),
                             motor_mode=1, arm_sdk_weight=0.25)
    idx = list(h.LEFT_ARM_MOTOR_INDICES)
    np.testing.assert_array_equal(cmd.q_rad[idx], q.astype(np.float32))
    assert cmd.q_rad[h.ARM_SDK_WEIGHT_INDEX] == 0.25
    assert cmd.motor_mode.sum() == 7 and cmd.kp_nm_per_rad.sum() == 7 * 40
    assert cmd.mode_machine == h.MODE_MACHINE_29DOF and cmd.mode_pr == 0
    m = h.decode_low_cmd(h.encode_low_cmd(cmd)).motor(18)
    assert m == h.MotorCmd(mode=1, q_rad=float(np.float32(q[3])), dq_rad_s=0.0, tau_nm=1.0,
                           kp_nm_per_rad=40.0, kd_nm_s_per_rad=2.0, reserve=0)
    with pytest.raises(h.FieldShapeError):
        h.left_arm_command(q, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), motor_mode=1, arm_sdk_weight=1.5)
    with pytest.raises(h.FieldShapeError):
        h.left_arm_command(q[:6], np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), motor_mode=1)


def test_field_validation():
    with pytest.raises(h.FieldShapeError) as e:
        h.LowCmd(q_rad=np.zeros(34))
    assert (e.value.field, e.value.expected, e.value.got) == ("q_rad", (35,), (34,))
    with pytest.raises(h.FieldShapeError):
        h.LowCmd(motor_mode=np.full(35, 256))  # would wrap in uint8
    with pytest.raises(h.FieldShapeError):
        h.LowState(tick_ms=-1)
    with pytest.raises(h.FieldShapeError):
        h.LowCmd(motor_mode=np.full(35, 1.5))


# --------------------------------------------------------------------------------------
# Malformed payloads and counting helpers
# --------------------------------------------------------------------------------------


def _bad_payloads(good: bytes) -> dict[str, object]:
    return {
        "empty": b"",
        "short": good[:3],
        "header_only": good[:4],
        "big_endian_header": b"\x00\x00\x00\x00" + good[4:],
        "xcdr2_header": b"\x00\x07\x00\x00" + good[4:],
        "one_byte_short": good[:-1],
        "one_byte_long": good + b"\x00",
        "not_bytes": None,
        "text": "not a payload",
    }


@pytest.mark.parametrize(
    "decode,encode",
    [
        (h.decode_low_state, lambda: h.encode_low_state(random_state(0))),
        (h.decode_arm_state, lambda: h.encode_low_state(random_state(0))),
        (h.decode_low_cmd, lambda: h.encode_low_cmd(random_cmd(0))),
    ],
)
def test_malformed_payloads_raise_malformed(decode, encode):
    good = encode()
    for name, bad in _bad_payloads(good).items():
        with pytest.raises(h.MalformedPayload) as e:
            decode(bad)
        assert isinstance(e.value, h.CodecError), name
        expected_len = len(bad) if isinstance(bad, bytes) else -1
        assert e.value.length == expected_len, name


def test_wrong_message_type_is_malformed():
    with pytest.raises(h.MalformedPayload):
        h.decode_low_state(h.encode_low_cmd(h.LowCmd()))
    with pytest.raises(h.MalformedPayload):
        h.decode_low_cmd(h.encode_low_state(h.LowState()))


def test_bad_crc():
    cmd = random_cmd(4)
    good = bytearray(h.encode_low_cmd(cmd))
    flipped = bytearray(good)
    flipped[4 + 100] ^= 0x01  # a bit of some motor's float
    with pytest.raises(h.CrcMismatch) as e:
        h.decode_low_cmd(bytes(flipped))
    assert e.value.got == crc_ref(cmd) and e.value.expected != e.value.got
    wrong_crc = bytearray(good)
    wrong_crc[-4:] = (crc_ref(cmd) ^ 0xDEADBEEF).to_bytes(4, "little")
    with pytest.raises(h.CrcMismatch) as e:
        h.decode_low_cmd(bytes(wrong_crc))
    assert (e.value.expected, e.value.got) == (crc_ref(cmd), crc_ref(cmd) ^ 0xDEADBEEF)
    assert_cmd_equal(h.decode_low_cmd(bytes(wrong_crc), verify_crc=False), cmd)


def test_safe_helpers_count():
    stats = h.CodecStats()
    state_payload = h.encode_low_state(random_state(2))
    cmd_payload = bytearray(h.encode_low_cmd(random_cmd(2)))
    assert h.safe_decode_low_state(state_payload, stats) is not None
    assert h.safe_decode_arm_state(state_payload, stats) is not None
    assert h.safe_decode_low_cmd(bytes(cmd_payload), stats) is not None
    for bad in _bad_payloads(state_payload).values():
        assert h.safe_decode_low_state(bad, stats) is None
        assert h.safe_decode_arm_state(bad, stats) is None
    cmd_payload[10] ^= 0xFF
    assert h.safe_decode_low_cmd(bytes(cmd_payload), stats) is None
    n_bad = len(_bad_payloads(state_payload))
    assert stats.as_dict() == {"received": 3 + 2 * n_bad + 1, "malformed": 2 * n_bad, "crc_errors": 1}
    assert stats.ok == 3
    assert isinstance(stats.last_error, h.CrcMismatch)


# --------------------------------------------------------------------------------------
# Import graph: robot_link is the bottom layer
# --------------------------------------------------------------------------------------


def test_robot_link_imports_only_allowed_modules():
    allowed_third_party = {"numpy", "crcmod", "zenoh"}
    project = {"arm", "power", "safety", "sim_backend", "policy_runtime", "training", "service", "deploy"}
    import sys

    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    for path in (Path(h.__file__).parent).glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                roots = [] if node.level else [(node.module or "").split(".")[0]]
            else:
                continue
            for root in roots:
                assert root not in project, (path.name, root)
                assert root in stdlib | allowed_third_party | {"robot_link", "hw_interface"}, (path.name, root)
