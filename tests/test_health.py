"""Robot health: the BmsState_ codec against an independent CDR implementation, the health
fields of the LowState_ fast path, the thermal model against its closed form, the health
guards, and the controller manager stopping on a motor error."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from arm import load_arm_model
from power.model import load_power_params
from power.thermal import ThermalModel, ThermalParams, ThermalParamsError
from robot_link import bms_codec as bms
from robot_link import hg_codec as hg
from robot_link.health import MOTORSTATE_BITS, RobotHealth, motorstate_names, tilt_from_quaternion_wxyz
from safety.health import HealthGuard, HealthLimits, MotorErrorTrip, MotorOverheatTrip, RobotTypeTrip
from tests.test_hg_codec import random_state

ARM = load_arm_model()
B = tuple(float(v) for v in load_power_params().b)
PARAMS = ThermalParams(B)

_BMS_MSG = """
uint8 version_high
uint8 version_low
uint8 fn
uint16[40] cell_vol
uint32[3] bmsvoltage
int32 current
uint8 soc
uint8 soh
int16[12] temperature
uint16 cycle
uint16 manufacturer_date
uint32[5] bmsstate
uint32[3] reserve
"""


@pytest.fixture(scope="module")
def typestore():
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(_BMS_MSG, "unitree_hg/msg/BmsState"))
    return store


def random_bms(seed: int) -> bms.BmsState:
    r = np.random.default_rng(seed)
    return bms.BmsState(int(r.integers(256)), int(r.integers(256)), int(r.integers(256)),
                        r.integers(0, 2**16, 40), r.integers(0, 2**32, 3), int(r.integers(-2**31, 2**31)),
                        int(r.integers(101)), int(r.integers(101)), r.integers(-2**15, 2**15, 12),
                        int(r.integers(2**16)), int(r.integers(2**16)), r.integers(0, 2**32, 5), r.integers(0, 2**32, 3))


def _fields(b: bms.BmsState) -> dict:
    return {name: getattr(b, name) for name in bms.BMS_STATE_CDR_DTYPE.names}


@pytest.mark.parametrize("seed", range(5))
def test_bms_state_bytes_match_rosbags(typestore, seed):
    ours = random_bms(seed)
    T = typestore.types["unitree_hg/msg/BmsState"]
    theirs = bytes(typestore.serialize_cdr(T(**_fields(ours)), "unitree_hg/msg/BmsState"))
    assert len(theirs) == bms.BMS_STATE_PAYLOAD_SIZE == 168
    assert bms.encode_bms_state(ours) == theirs
    back = bms.decode_bms_state(theirs)
    for name, value in _fields(ours).items():
        np.testing.assert_array_equal(getattr(back, name), value, err_msg=name)
    decoded = typestore.deserialize_cdr(bms.encode_bms_state(ours), "unitree_hg/msg/BmsState")
    assert decoded.current == ours.current and decoded.soc == ours.soc


def test_bms_malformed_payload_raises():
    good = bms.encode_bms_state(bms.BmsState())
    for bad in (good[:-1], b"\x01\x00" + good[2:], b""):
        with pytest.raises(hg.MalformedPayload):
            bms.decode_bms_state(bad)


def test_battery_energy_is_the_integral_of_v_times_i():
    # 20 Hz samples of a constant 50 V x 2 A: 100 W over 1 s (edges held at the nearest sample)
    samples = [bms.BatterySample(10.0 + 0.05 * k, 50.0, 2.0, 80.0, 100.0) for k in range(21)]
    out = bms.energy_between(samples, 10.0, 11.0)
    assert out["energy_j"] == pytest.approx(100.0) and out["samples"] == 21
    assert out["mean_interval_s"] == pytest.approx(0.05)
    assert math.isnan(bms.energy_between(samples, 20.0, 21.0)["energy_j"])
    s = bms.battery_sample(bms.BmsState(bmsvoltage=[50400, 0, 0], current=-1500, soc=42), 3.0, bms.BatteryScale(0.001, -0.001))
    assert (s.voltage_v, s.current_a, s.soc_pct, s.power_w) == pytest.approx((50.4, 1.5, 42.0, 75.6))


@pytest.mark.parametrize("seed", range(3))
def test_arm_fast_path_health_fields_match_the_full_decoder(seed):
    state = random_state(seed)
    payload = hg.encode_low_state(state)
    full, arm = hg.decode_low_state(payload), hg.decode_arm_state(payload)
    idx = list(hg.LEFT_ARM_MOTOR_INDICES)
    np.testing.assert_array_equal(arm.temperature_c, full.motor_temperature_c[idx])
    np.testing.assert_array_equal(arm.motorstate, full.motorstate[idx])
    np.testing.assert_array_equal(arm.waist_q_rad, full.q_rad[[12, 13, 14]])
    np.testing.assert_array_equal(arm.imu_quaternion_wxyz, full.imu.quaternion_wxyz)


def test_motorstate_names():
    assert motorstate_names(0) == ()
    for bit, name in MOTORSTATE_BITS.items():
        assert motorstate_names(bit) == (name,)
    assert motorstate_names(0x200 | 0x1000) == ("winding_overheat", "output_encoder_error")
    assert motorstate_names(0x10000) == ("unknown_0x10000",)
    assert tilt_from_quaternion_wxyz([1, 0, 0, 0]) == 0.0
    a = 0.3
    assert tilt_from_quaternion_wxyz([math.cos(a / 2), math.sin(a / 2), 0, 0]) == pytest.approx(a)


# ----------------------------------------------------------------------------- thermal
def test_thermal_step_response_is_the_closed_form():
    tau = np.array([6.0, 3.0, 1.0, 4.0, 1.0, 0.5, 0.5])
    m = ThermalModel(PARAMS, winding_c=40.0)
    for _ in range(6000):  # 60 s at 100 Hz
        m.step(tau, 0.01)
    t_ss = PARAMS.ambient_c + PARAMS.r_k_per_w * PARAMS.b * tau ** 2
    expected = t_ss + (40.0 - t_ss) * np.exp(-60.0 / PARAMS.tau_s)
    np.testing.assert_allclose(m.winding_c, expected, rtol=0, atol=1e-9)
    # the exact discretisation does not depend on the step
    m2 = ThermalModel(PARAMS, winding_c=40.0)
    for _ in range(30000):
        m2.step(tau, 0.002)
    np.testing.assert_allclose(m2.winding_c, m.winding_c, atol=1e-9)
    np.testing.assert_allclose(m2.casing_c, m.casing_c, atol=0.02)  # the casing lags a stepped winding
    assert np.all(m.casing_c < m.winding_c)


def test_thermal_cooling_time_reaches_the_clear_level():
    hold = np.array([3.0, 1.0, 0, 1.0, 0, 0, 0])
    m = ThermalModel(PARAMS, winding_c=100.0)
    t = m.cooling_time_s(85.0, hold)
    assert np.all(np.isfinite(t)) and np.all(t > 0)
    n = int(round(t[0] / 0.01))
    for _ in range(n):
        m.step(hold, 0.01)
    assert m.winding_c[0] == pytest.approx(85.0, abs=0.01)
    heavy = np.array([10.0, 0, 0, 0, 0, 0, 0])  # holds shoulder pitch above 85 degC for ever
    assert math.isinf(ThermalModel(PARAMS, winding_c=100.0).cooling_time_s(85.0, heavy)[0])


def test_thermal_params_are_validated():
    with pytest.raises(ThermalParamsError):
        ThermalParams(B, resistance_k_per_w=-1.0)
    with pytest.raises(ThermalParamsError):
        ThermalParams(B, casing_fraction=1.5)


# ----------------------------------------------------------------------------- guards
def health(winding=30.0, casing=30.0, motorstate=None, mode=5, waist=(0, 0, 0), quat=(1, 0, 0, 0),
           since=float("nan")) -> RobotHealth:
    t = np.zeros((7, 2))
    t[:, 0], t[:, 1] = casing, winding
    return RobotHealth(t, np.zeros(7, int) if motorstate is None else np.asarray(motorstate), mode,
                       np.asarray(waist, float), np.asarray(quat, float), 0, since)


def guard(**limits) -> HealthGuard:
    return HealthGuard(HealthLimits(**limits), PARAMS, tuple(ARM.joint_names))


def test_motor_error_trip_names_its_bits_and_latency():
    g = guard()
    ms = np.zeros(7, int)
    ms[3] = 0x200
    g.update(10.0, health(motorstate=ms, since=9.995), np.zeros(7))
    trip = g.check(10.0, engaged=True, reaching=True)
    assert isinstance(trip, MotorErrorTrip) and trip.reason == "winding_overheat"
    d = trip.to_dict()
    assert d["joint"] == "left_elbow_joint" and d["motorstate_hex"] == "0x200" and d["latency_s"] == pytest.approx(0.005)
    assert g.refusal()["error"] == "motor_error"


def test_temperature_warning_refuses_with_hysteresis_and_stop_trips():
    g = guard()
    g.update(0.0, health(winding=89.0), np.zeros(7))
    assert g.refusal() is None and g.check(0.0, True, True) is None
    g.update(0.01, health(winding=91.0), np.zeros(7))
    r = g.refusal()
    assert r["error"] == "motor_hot" and r["sensor"] == "winding" and r["source"] == "measured"
    assert r["temperature_c"] == 91.0 and r["limit_c"] == 90.0 and r["clear_below_c"] == 85.0
    assert r["cooled_in_s"] > 0
    g.update(0.02, health(winding=86.0), np.zeros(7))  # below the warning, not yet clear
    assert g.refusal()["error"] == "motor_hot"
    g.update(0.03, health(winding=84.0), np.zeros(7))
    assert g.refusal() is None
    g.update(0.04, health(winding=110.0), np.zeros(7))
    trip = g.check(0.04, True, False)
    assert isinstance(trip, MotorOverheatTrip) and trip.to_dict()["sensor"] == "winding"
    g.update(0.05, health(winding=50.0, casing=80.0), np.zeros(7))
    assert g.check(0.05, True, False).to_dict()["sensor"] == "casing"


def test_model_temperatures_guard_without_a_robot_and_heat_under_load():
    g = guard()
    tau = np.zeros(7)
    tau[0] = 10.0  # 41.8 W of copper loss on the shoulder pitch: steady state 192 degC
    t = 0.0
    while g.refusal() is None and t < 600.0:
        t += 0.01
        g.update(t, None, tau)
    r = g.refusal()
    assert r is not None and r["error"] == "motor_hot" and r["source"] == "model" and r["joint"] == "left_shoulder_pitch_joint"
    assert r["cooled_in_s"] is None  # that load keeps it hot: release to cool
    expected = ThermalModel(PARAMS)
    expected.run(np.tile(tau, (int(round(t / 0.01)) - 1, 1)), 0.01)
    assert g.model.winding_c[0] == pytest.approx(expected.winding_c[0], abs=1e-6)


def test_robot_type_posture_and_battery():
    g = guard()
    g.update(0.0, health(mode=4), np.zeros(7))
    assert g.engage_refusal()["error"] == "robot_type_mismatch" and g.engage_refusal()["value"] == 4
    assert g.check(0.0, engaged=False, reaching=False) is None  # released: refused, not tripped
    assert isinstance(g.check(0.0, engaged=True, reaching=False), RobotTypeTrip)
    g.update(0.01, health(waist=(0, 0.05, 0)), np.zeros(7))
    assert g.refusal()["error"] == "waist_deviation" and g.refusal()["joint"] == "waist_roll_joint"
    assert g.check(0.01, True, reaching=False) is None
    assert g.check(0.01, True, reaching=True).reason == "waist_deviation"
    a = 0.2
    g.update(0.02, health(quat=(math.cos(a / 2), 0, math.sin(a / 2), 0)), np.zeros(7))
    assert g.check(0.02, True, reaching=True).reason == "pelvis_tilt"
    g.update(0.03, health(), np.zeros(7))
    assert g.refusal(battery_soc_pct=24.0)["error"] == "battery_low"
    assert g.refusal(battery_soc_pct=26.0) is None and g.refusal() is None


# ----------------------------------------------------------------------------- the manager
class _HealthBackend:
    """A kinematic backend whose samples carry a robot health record (a test double for
    the robot link's health; everything else is the real kinematic backend)."""

    def __init__(self, inner) -> None:
        self.inner, self.name = inner, "health-double"
        self.health = health()

    def read_state(self):
        import dataclasses

        return dataclasses.replace(self.inner.read_state(), health=self.health)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_manager_aborts_a_reach_on_a_motor_error_and_latches():
    from policy_runtime.controllers import MinJerkController, ReachTarget
    from policy_runtime.energy import build_power_model
    from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
    from policy_runtime.manager import ArmState, ControllerManager, Reach
    from safety.pipeline import FaultLatch, SafetyPipeline
    from sim_backend.kinematic import KinematicBackend

    backend = _HealthBackend(KinematicBackend(ARM))
    q0 = ARM.q_centre_rad.copy()
    backend.reset(q0)
    latch = FaultLatch()
    loop = ControlLoop(backend, ARM, SafetyPipeline.for_arm(ARM, proximity=False), latch, build_power_model(ARM),
                       LoopConfig(), SimulatedClock())
    q_goal = q0 + 0.3
    p, R = ARM.fk(q_goal)
    reach = Reach("t1", MinJerkController(2.5, 0.01), ReachTarget(p, R, q_goal), LoopConfig(), threading.Event())
    queue = [reach]
    ended = []
    mgr = ControllerManager(loop, lambda: queue.pop() if queue else None, on_reach_end=lambda r, run: ended.append(run))
    t = 0.0
    for _ in range(5):
        mgr.tick(t)
        t += 0.01
    assert mgr.state in (ArmState.REACHING, ArmState.SETTLING)
    ms = np.zeros(7, int)
    ms[3] = 0x200
    backend.health = health(motorstate=ms)
    mgr.tick(t)
    assert ended and ended[0].outcome().reason == "winding_overheat"
    assert latch.reason == "winding_overheat" and mgr.state is ArmState.FAULTED


def test_manager_does_not_engage_another_robot_type():
    from policy_runtime.energy import build_power_model
    from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
    from policy_runtime.manager import ArmState, ControllerManager
    from safety.pipeline import FaultLatch, SafetyPipeline
    from sim_backend.kinematic import KinematicBackend

    backend = _HealthBackend(KinematicBackend(ARM))
    backend.reset(ARM.q_centre_rad.copy())
    backend.health = health(mode=4)
    loop = ControlLoop(backend, ARM, SafetyPipeline.for_arm(ARM, proximity=False), FaultLatch(),
                       build_power_model(ARM), LoopConfig(), SimulatedClock())
    mgr = ControllerManager(loop, lambda: None, engage=True)
    for k in range(5):
        mgr.tick(0.01 * k)
    assert mgr.state is ArmState.RELEASED and mgr.engage_blocked["expected"] == 5
    backend.health = health(mode=5)
    mgr.tick(0.05)
    assert mgr.state is ArmState.HOLDING


def test_emulator_plays_temperatures_motor_errors_and_the_battery():
    from sim_backend.emulator_config import BMS_PERIOD_S, STEP_PERIOD_S, EmulatorConfig
    from sim_backend.robot_emulator import RobotEmulator

    emu = RobotEmulator(EmulatorConfig(q0_rad=(0.2, 0.3, 0.0, 0.8, 0.0, 0.0, 0.0), winding_c=((0, 100.0),),
                                       motorstate_events=((3, 0x200, 0.1),), soc_pct=10.0, standby_w=20.0,
                                       waist_rad=(0.02, 0.0, 0.0), mode_machine=4))
    n_bms = int(round(BMS_PERIOD_S / STEP_PERIOD_S))
    payloads, batteries = [], []
    for k in range(2 * n_bms):
        payloads.append(emu.step())
        b = emu.take_bms_payload()
        if b is not None:
            batteries.append((k, bms.decode_bms_state(b)))
    assert [k + 1 for k, _ in batteries] == [n_bms, 2 * n_bms]  # one BmsState_ per 50 ms
    first = hg.decode_arm_state(payloads[0])
    last = hg.decode_arm_state(payloads[-1])
    assert first.temperature_c[0, 1] == 100.0 and first.mode_machine == 4
    assert first.temperature_c[0, 0] == pytest.approx(25 + 0.6 * 75, abs=0.5)  # casing at its steady share
    assert first.waist_q_rad[0] == pytest.approx(0.02)
    assert first.motorstate[3] == 0 and last.motorstate[3] == 0x200  # from 0.1 s of simulated time on
    _, b = batteries[-1]
    assert b.soc == 10 and b.bmsvoltage[0] == 50400
    # current = (arm power + standby) / V: at least the 20 W standby
    assert b.current / 1000 * 50.4 >= 20.0 - 0.1
    assert emu.health()["energy_j"] == pytest.approx(sum(bb.current / 1000 * 50.4 * BMS_PERIOD_S for _, bb in batteries), rel=0.01)


# ------------------------------------------------------------------ cool-down
Q_RAISED_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])  # ~5 N m on the shoulder (benchmarks/thermal_reaches)


def _poll(predicate, timeout_s: float = 60.0, what: str = "condition"):
    import time

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_hot_joint_held_where_it_heats_is_moved_to_the_cool_down_pose(tmp_path):
    """A shoulder at 95 degC held raised (steady winding far above the clear level): client
    reaches are refused, the supervisor submits one admitted cool-down reach (recorded,
    purpose cool_down), the hand ends at the cool-down pose, where the refusal gets a finite
    cooling time and no second cool-down is asked for."""
    from fastapi.testclient import TestClient

    from arm.kinematics import matrix_to_quat_wxyz
    from service.api import create_app
    from service.cooling import CoolDown
    from service.settings import load_settings
    from service.trials import TrialManager

    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   cool_down=False, thermal_ambient_c=70.0))
    m.start()
    try:
        client = TestClient(create_app(m))
        p, R = ARM.fk(Q_RAISED_RAD)
        body = {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "controller": "minjerk"}
        r = client.post("/reach?wait=true", json=body)
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.json()
        cooling = CoolDown(m, m.settings.cool_down_q_rad)
        assert cooling.needed() is None  # nothing is hot yet
        winding = m.health.model.winding_c.copy()
        winding[0] = 95.0
        m.health.set_model_temperatures(winding_c=winding)
        why = _poll(lambda: (m.controller.wake(), m.health_refusal())[1], what="the motor_hot refusal")
        assert why["error"] == "motor_hot" and why["joint"] == "left_shoulder_pitch_joint"
        assert why["cooled_in_s"] is None  # the raised hold keeps it above the clear level
        assert client.post("/reach", json=body).status_code == 409  # a client reach: refused
        out = cooling.check()
        assert out is not None and cooling.started == 1
        tid = out["trial_id"]
        rec = _poll(lambda: (r := m.get(tid)).status in ("succeeded", "failed", "aborted") and r,
                    what="the cool-down trial's end")
        assert rec.status == "succeeded", rec.result
        assert rec.request["purpose"] == "cool_down" and rec.controller == "minjerk"
        p_now, _ = ARM.fk(m.controller.latest.q_rad)
        assert np.linalg.norm(p_now - cooling.p_cool_m) < 0.02
        why = _poll(lambda: (m.controller.wake(), w := m.health_refusal())[1] is not None
                    and w.get("cooled_in_s") is not None and w,
                    what="a finite cooling time at the cool-down pose")
        assert why["error"] == "motor_hot" and 0.0 < why["cooled_in_s"] < 600.0
        assert cooling.needed() is None and cooling.check() is None and cooling.started == 1
        assert client.post("/reach", json=body).status_code == 409  # still refused until it has cooled
    finally:
        m.close()


def test_cool_down_pose_is_validated():
    from service.cooling import CoolDown

    class _T:
        arm = ARM

    with pytest.raises(ValueError, match="joint limits"):
        CoolDown(_T(), [9.0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        CoolDown(_T(), [float("nan")] * 7)
