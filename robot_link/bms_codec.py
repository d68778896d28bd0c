"""Codec of ``unitree_hg::msg::dds_::BmsState_`` (the G1 battery, topic ``rt/lf/bmsstate``).

IDL (reference README, "Robot health")::

    BmsState_ { uint8 version_high; uint8 version_low; uint8 fn; uint16 cell_vol[40];
                uint32 bmsvoltage[3]; int32 current; uint8 soc; uint8 soh;
                int16 temperature[12]; uint16 cycle; uint16 manufacturer_date;
                uint32 bmsstate[5]; uint32 reserve[3]; }

CDR body offsets (XCDR1, every primitive aligned to its size from the body start, as in
``robot_link.cdr``): version_high 0, version_low 1, fn 2, cell_vol 4 (1 byte of
padding), bmsvoltage 84, current 96, soc 100, soh 101, temperature 102, cycle 126,
manufacturer_date 128, bmsstate 132 (2 bytes of padding), reserve 152; 164 bytes in all,
168 with the encapsulation header. Checked against rosbags' CDR serialiser in
``tests/test_health.py``.

Units: the IDL gives none. Unitree's code treats ``soc`` as percent. ``bmsvoltage`` and
``current`` are raw counts here: :class:`BatteryScale` turns them into volts and amperes
and must be read from a recording of the real robot before an energy figure is trusted
(the emulator, ``sim_backend.robot_emulator``, writes millivolts and milliamperes,
discharge positive: :data:`EMULATOR_SCALE`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot_link.cdr import (
    ENCAPSULATION_HEADER_CDR_LE,
    HEADER_SIZE_BYTES,
    cdr_body,
    struct_dtype,
    trusted,
    wire_array,
    wire_scalar,
)

#: Topic of the battery state (reference README).
TOPIC_BMSSTATE = "rt/lf/bmsstate"
_LE = "<"
BMS_STATE_CDR_DTYPE = struct_dtype(
    [
        ("version_high", "u1", 0),
        ("version_low", "u1", 1),
        ("fn", "u1", 2),
        ("cell_vol", (_LE + "u2", (40,)), 4),
        ("bmsvoltage", (_LE + "u4", (3,)), 84),
        ("current", _LE + "i4", 96),
        ("soc", "u1", 100),
        ("soh", "u1", 101),
        ("temperature", (_LE + "i2", (12,)), 102),
        ("cycle", _LE + "u2", 126),
        ("manufacturer_date", _LE + "u2", 128),
        ("bmsstate", (_LE + "u4", (5,)), 132),
        ("reserve", (_LE + "u4", (3,)), 152),
    ],
    164,
)
BMS_STATE_CDR_BODY_SIZE = 164
BMS_STATE_PAYLOAD_SIZE = HEADER_SIZE_BYTES + BMS_STATE_CDR_BODY_SIZE  # 168


@dataclass(frozen=True, eq=False)
class BmsState:
    """``BmsState_`` with numpy arrays for the array members (raw counts, see the module
    docstring for units)."""

    version_high: int = 0
    version_low: int = 0
    fn: int = 0
    cell_vol: np.ndarray = field(default_factory=lambda: np.zeros(40, np.uint16))
    bmsvoltage: np.ndarray = field(default_factory=lambda: np.zeros(3, np.uint32))
    current: int = 0
    soc: int = 0
    soh: int = 0
    temperature: np.ndarray = field(default_factory=lambda: np.zeros(12, np.int16))
    cycle: int = 0
    manufacturer_date: int = 0
    bmsstate: np.ndarray = field(default_factory=lambda: np.zeros(5, np.uint32))
    reserve: np.ndarray = field(default_factory=lambda: np.zeros(3, np.uint32))

    def __post_init__(self) -> None:
        s = object.__setattr__
        for name, dtype in (("version_high", "u1"), ("version_low", "u1"), ("fn", "u1"), ("current", "<i4"),
                            ("soc", "u1"), ("soh", "u1"), ("cycle", "<u2"), ("manufacturer_date", "<u2")):
            s(self, name, wire_scalar(name, getattr(self, name), dtype))
        for name, dtype, n in (("cell_vol", "<u2", 40), ("bmsvoltage", "<u4", 3), ("temperature", "<i2", 12),
                               ("bmsstate", "<u4", 5), ("reserve", "<u4", 3)):
            s(self, name, wire_array(name, getattr(self, name), dtype, (n,)).copy())


_FIELDS = [name for name in BMS_STATE_CDR_DTYPE.names]


def encode_bms_state(state: BmsState) -> bytes:
    """Payload (header + CDR body, 168 bytes) of ``state``."""
    out = np.zeros(BMS_STATE_PAYLOAD_SIZE, dtype=np.uint8)
    out[:HEADER_SIZE_BYTES] = np.frombuffer(ENCAPSULATION_HEADER_CDR_LE, np.uint8)
    b = out[HEADER_SIZE_BYTES:].view(BMS_STATE_CDR_DTYPE)[0]
    for name in _FIELDS:
        b[name] = getattr(state, name)
    return out.tobytes()


def decode_bms_state(payload: bytes) -> BmsState:
    """BmsState from a payload.

    Raises:
        robot_link.cdr.MalformedPayload: wrong length or encapsulation header.
    """
    raw = cdr_body(payload, BMS_STATE_CDR_BODY_SIZE, "BmsState_")
    b = raw.view(BMS_STATE_CDR_DTYPE)[0]
    values = {}
    for name in _FIELDS:
        v = b[name]
        values[name] = v.copy() if isinstance(v, np.ndarray) else int(v)
    return trusted(BmsState, **values)


@dataclass(frozen=True)
class BatteryScale:
    """Raw ``BmsState_`` counts to SI units.

    Attributes:
        voltage_v_per_count: volts per count of ``bmsvoltage[0]`` [V].
        current_a_per_count: amperes per count of ``current`` [A]; its sign makes a
            discharge positive.
    """

    voltage_v_per_count: float = 0.001
    current_a_per_count: float = 0.001


#: What ``g1reach sim`` writes: millivolts and milliamperes, discharge positive. An
#: assumption for the robot until a recording says otherwise (module docstring).
EMULATOR_SCALE = BatteryScale(0.001, 0.001)


@dataclass(frozen=True, slots=True)
class BatterySample:
    """One battery reading in SI units.

    Attributes:
        received_s: ``time.monotonic()`` at reception [s].
        voltage_v: pack voltage [V]; current_a: pack current, discharge positive [A].
        soc_pct: state of charge [%]; soh_pct: state of health [%].
    """

    received_s: float
    voltage_v: float
    current_a: float
    soc_pct: float
    soh_pct: float

    @property
    def power_w(self) -> float:
        """Electrical power drawn from the pack [W] (V I)."""
        return self.voltage_v * self.current_a


def battery_sample(state: BmsState, received_s: float, scale: BatteryScale) -> BatterySample:
    """The SI reading of a decoded ``BmsState_`` received at ``received_s`` [s]."""
    return BatterySample(float(received_s), float(state.bmsvoltage[0]) * scale.voltage_v_per_count,
                         float(state.current) * scale.current_a_per_count, float(state.soc), float(state.soh))


def energy_between(samples: list[BatterySample], t0_s: float, t1_s: float) -> dict:
    """Energy drawn from the pack between ``t0_s`` and ``t1_s`` [s, monotonic]: the trapezoid
    rule over P = V I of the samples received in that window, plus the window's edges
    held at the nearest sample's power. Returns ``energy_j`` [J] (nan without a sample in
    the window), ``samples``, ``duration_s`` and ``mean_interval_s`` (the time resolution)."""
    inside = [s for s in samples if t0_s <= s.received_s <= t1_s]
    if not inside:
        return {"energy_j": float("nan"), "samples": 0, "duration_s": float(t1_s - t0_s),
                "mean_interval_s": float("nan")}
    t = np.array([s.received_s for s in inside])
    p = np.array([s.power_w for s in inside])
    e = float(np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(t))) if len(t) > 1 else 0.0
    e += p[0] * (t[0] - t0_s) + p[-1] * (t1_s - t[-1])
    interval = float(np.mean(np.diff(t))) if len(t) > 1 else float("nan")
    return {"energy_j": e, "samples": len(inside), "duration_s": float(t1_s - t0_s), "mean_interval_s": interval}
