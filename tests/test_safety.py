"""Tests of the safety layer (guards, clamp, pipeline, latch) on plain numpy arrays."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from arm import load_arm_model
from arm.model import DQ_MAX_RAD_S, JOINT_NAMES
from safety import (
    SAFE_STOP_KD_NM_S_PER_RAD,
    SAFE_STOP_KP_NM_PER_RAD,
    FaultLatch,
    FiniteGuard,
    JointLimitTrip,
    JointLimitWatchdog,
    JointVelocityTrip,
    JointVelocityWatchdog,
    MalformedArrayTrip,
    NegativeGainTrip,
    NonFiniteTrip,
    PdCommand,
    SafetyConfigError,
    SafetyPipeline,
    SafetyTrip,
    StaleStateTrip,
    StaleStateWatchdog,
    TorqueClamp,
    TorqueLimitTrip,
    predicted_pd_torque_nm,
    safe_stop_command,
    shape_pd_target,
)

REPO = Path(__file__).resolve().parents[1]
N = 7


@pytest.fixture(scope="module")
def arm():
    return load_arm_model()


@pytest.fixture()
def pipeline(arm):
    return SafetyPipeline.for_arm(arm)


# ----------------------------------------------------------------- joint limits
def test_joint_limit_watchdog_nominal(arm):
    wd = JointLimitWatchdog(arm.q_min_rad, arm.q_max_rad)
    assert wd.margin_rad == 0.05
    for q in (arm.q_centre_rad, arm.q_min_rad, arm.q_max_rad, arm.q_max_rad + 0.049, arm.q_min_rad - 0.049):
        assert wd.check(q) is None


def test_joint_limit_watchdog_trips_upper_and_lower(arm):
    wd = JointLimitWatchdog(arm.q_min_rad, arm.q_max_rad, margin_rad=0.05)
    q = arm.q_centre_rad.copy()
    q[3] = arm.q_max_rad[3] + 0.06
    trip = wd.check(q)
    assert isinstance(trip, JointLimitTrip) and trip.reason == "joint_limit"
    assert (trip.joint_index, trip.joint) == (3, JOINT_NAMES[3])
    assert trip.value == pytest.approx(q[3])
    assert trip.limit == pytest.approx(arm.q_max_rad[3] + 0.05)

    q = arm.q_centre_rad.copy()
    q[0] = arm.q_min_rad[0] - 0.1
    q[6] = arm.q_max_rad[6] + 0.3  # the larger violation is reported
    trip = wd.check(q)
    assert trip.joint_index == 6 and trip.limit == pytest.approx(arm.q_max_rad[6] + 0.05)
    q[6] = arm.q_centre_rad[6]
    trip = wd.check(q)
    assert trip.joint_index == 0 and trip.limit == pytest.approx(arm.q_min_rad[0] - 0.05)
    d = trip.to_dict()
    assert d["reason"] == "joint_limit" and d["joint"] == JOINT_NAMES[0] and d["unit"] == "rad"
    json.dumps(d)


def test_joint_limit_watchdog_rejects_bad_config(arm):
    with pytest.raises(SafetyConfigError):
        JointLimitWatchdog(arm.q_max_rad, arm.q_min_rad)
    with pytest.raises(SafetyConfigError):
        JointLimitWatchdog(arm.q_min_rad, arm.q_max_rad, margin_rad=-0.1)


# ------------------------------------------------------------------- velocity
def test_joint_velocity_watchdog(arm):
    wd = JointVelocityWatchdog()
    assert np.all(wd.limit_rad_s == 12.0) and np.all(wd.limit_rad_s > 8.79)  # paper tab:hw_perjoint max
    assert wd.check(np.full(N, DQ_MAX_RAD_S)) is None
    assert wd.check(np.full(N, -12.0)) is None
    dq = np.zeros(N)
    dq[5] = -12.5
    trip = wd.check(dq)
    assert isinstance(trip, JointVelocityTrip) and trip.reason == "joint_velocity"
    assert (trip.joint_index, trip.joint, trip.value, trip.limit) == (5, JOINT_NAMES[5], -12.5, 12.0)
    json.dumps(trip.to_dict())


# ---------------------------------------------------------------------- stale
def test_stale_state_watchdog():
    wd = StaleStateWatchdog()
    assert wd.max_age_s == 0.030
    for k in range(20):  # a new sample every 10 ms never trips
        assert wd.check(k * 0.01, seq=k, stamp_s=k * 0.01) is None
    t0 = 0.19  # last new sample (seq 19) seen at t0
    assert wd.check(t0 + 0.010, 19, 0.19) is None
    assert wd.check(t0 + 0.029, 19, 0.19) is None
    trip = wd.check(t0 + 0.031, 19, 0.19)
    assert StaleStateWatchdog().check(0.0, 1, 0.0) is None
    edge = StaleStateWatchdog()
    edge.check(0.0, 1, 0.0)
    assert edge.check(0.01 + 0.01 + 0.01, 1, 0.0) is not None  # exactly 30 ms (float sum) trips
    assert isinstance(trip, StaleStateTrip) and trip.reason == "stale_state"
    assert trip.age_s == pytest.approx(0.031) and trip.limit_s == 0.030 and trip.seq == 19
    assert wd.check(t0 + 0.040, 20, 0.20) is None  # a new sample clears it
    wd.reset()
    assert wd.check(5.0, 20, 0.20) is None  # after reset the first sample is new
    json.dumps(trip.to_dict())


def test_stale_state_watchdog_measures_age_from_the_receive_time():
    wd = StaleStateWatchdog()
    # the loop sees seq 1 at t = 1.000 s, but the backend received it at 0.995 s: the age
    # counts from the receive time, not from the tick that first saw it
    assert wd.check(1.000, 1, 0.0, received_s=0.995) is None
    assert wd.check(1.020, 1, 0.0, received_s=0.995) is None  # 25 ms old
    trip = wd.check(1.025, 1, 0.0, received_s=0.995)  # 30 ms old: trips (seq-based: only 25 ms)
    assert isinstance(trip, StaleStateTrip) and trip.age_s == pytest.approx(0.030)
    assert wd.check(1.030, 2, 0.002, received_s=1.029) is None  # a fresh sample clears it
    # an old sample trips even when it is new to the watchdog (first call after a reset)
    wd.reset()
    trip = wd.check(2.0, 3, 0.004, received_s=1.9)
    assert trip is not None and trip.age_s == pytest.approx(0.1) and trip.seq == 3
    # nan (a simulator, or a loop clock that is not time.monotonic): the seq-based age
    wd.reset()
    assert wd.check(3.0, 4, 0.0, received_s=float("nan")) is None
    assert wd.check(3.029, 4, 0.0) is None
    assert wd.check(3.031, 4, 0.0, received_s=float("nan")).age_s == pytest.approx(0.031)


# --------------------------------------------------------------------- finite
def test_finite_guard():
    g = FiniteGuard()
    assert g.check({"observation": np.zeros(30), "action": np.zeros(N)}) is None
    a = np.zeros(N)
    a[2] = np.nan
    trip = g.check({"observation": np.zeros(30), "action": a})
    assert isinstance(trip, NonFiniteTrip) and trip.reason == "non_finite"
    assert (trip.array, trip.index) == ("action", 2) and np.isnan(trip.value)
    obs = np.zeros(30)
    obs[17] = -np.inf
    trip = g.check({"observation": obs, "action": a})
    assert (trip.array, trip.index, trip.value) == ("observation", 17, -np.inf)
    json.dumps(trip.to_dict())  # nan/inf reported as strings: valid JSON


# ---------------------------------------------------------------------- clamp
LIMIT_NM = np.array([25.0, 25.0, 25.0, 25.0, 25.0, 5.0, 5.0])
_gain = st.one_of(st.just(0.0), st.floats(0.0, 1e4))
_kd = st.one_of(st.just(0.0), st.floats(0.0, 1e3))


def _vec(lo, hi, elements=None):
    return hnp.arrays(float, N, elements=elements if elements is not None else st.floats(lo, hi))


@settings(max_examples=300, derandomize=True, deadline=None)
@given(q=_vec(-3.0, 3.0), dq=_vec(-6.0, 6.0), q_t=_vec(-6.0, 6.0), dq_c=_vec(-6.0, 6.0),
       kp=_vec(0, 0, _gain), kd=_vec(0, 0, _kd), ff_frac=_vec(-1.0, 1.0))
def test_torque_clamp_keeps_predicted_torque_within_limits(q, dq, q_t, dq_c, kp, kd, ff_frac):
    ff = ff_frac * LIMIT_NM  # |tau_ff| <= limit: always shapeable
    res = shape_pd_target(q, dq, q_t, dq_c, kp, kd, ff, LIMIT_NM)
    assert not res.unshapeable.any()
    tau_before = predicted_pd_torque_nm(q, dq, q_t, dq_c, kp, kd, ff)
    tau = predicted_pd_torque_nm(q, dq, res.q_target_rad, res.dq_cmd_rad_s, kp, kd, ff)
    scale = 1.0 + kp * (np.abs(q) + np.abs(q_t)) + kd * (np.abs(dq) + np.abs(dq_c)) + np.abs(ff)
    tol = 1e-12 * scale + 1e-9  # floating-point rounding of q + x - q
    assert np.all(np.abs(tau) <= LIMIT_NM + tol)
    np.testing.assert_array_equal(res.clamped, np.abs(tau_before) > LIMIT_NM)
    # unclamped joints untouched; clamped joints sit at the limit with the original sign
    keep = ~res.clamped
    np.testing.assert_array_equal(res.q_target_rad[keep], q_t[keep])
    np.testing.assert_array_equal(res.dq_cmd_rad_s[keep], dq_c[keep])
    assert np.all(np.abs(tau[res.clamped] - np.sign(tau_before[res.clamped]) * LIMIT_NM[res.clamped])
                  <= tol[res.clamped])


def test_torque_clamp_seeded_batch():
    """The same property on 5000 seeded random states (the function broadcasts over rows)."""
    rng = np.random.default_rng(0)
    m = 5000
    q, dq = rng.uniform(-3, 3, (m, N)), rng.uniform(-6, 6, (m, N))
    q_t, dq_c = rng.uniform(-10, 10, (m, N)), rng.uniform(-10, 10, (m, N))
    kp = rng.uniform(0, 1e5, (m, N)) * (rng.random((m, N)) > 0.2)
    kd = rng.uniform(0, 1e3, (m, N)) * (rng.random((m, N)) > 0.2)
    ff = rng.uniform(-1, 1, (m, N)) * LIMIT_NM
    res = shape_pd_target(q, dq, q_t, dq_c, kp, kd, ff, LIMIT_NM)
    tau = predicted_pd_torque_nm(q, dq, res.q_target_rad, res.dq_cmd_rad_s, kp, kd, ff)
    assert res.clamped.mean() > 0.3  # the sample really exercises the clamp
    assert np.all(np.abs(tau) <= LIMIT_NM + 1e-6)


def test_torque_clamp_shapes_dq_cmd_when_kp_zero():
    z = np.zeros(N)
    kd = np.full(N, 2.0)
    res = shape_pd_target(z, z, z, np.full(N, 100.0), z, kd, z, LIMIT_NM)
    np.testing.assert_allclose(res.dq_cmd_rad_s, LIMIT_NM / 2.0)
    np.testing.assert_array_equal(res.q_target_rad, z)
    assert res.clamped.all()


def test_torque_clamp_tiny_kp_shapes_through_kd():
    """A denormal kp cannot carry the correction (overflow): the clamp uses kd instead."""
    z = np.zeros(N)
    kp, kd = np.full(N, 2.2e-311), np.ones(N)
    dq = np.full(N, 30.0)
    res = shape_pd_target(z, dq, np.full(N, 1.0), z, kp, kd, z, LIMIT_NM)
    assert res.clamped.all() and not res.unshapeable.any()
    tau = predicted_pd_torque_nm(z, dq, res.q_target_rad, res.dq_cmd_rad_s, kp, kd, z)
    np.testing.assert_allclose(tau, -LIMIT_NM, rtol=1e-12)
    np.testing.assert_array_equal(res.q_target_rad, np.full(N, 1.0))


def test_torque_clamp_unshapeable_feed_forward_trips(pipeline):
    z = np.zeros(N)
    ff = z.copy()
    ff[5] = 6.0  # wrist pitch limit 5 N m, no gains to shape
    with pytest.raises(TorqueLimitTrip) as exc:
        pipeline.shape_command(z, z, z, z, z, z, ff)
    t = exc.value
    assert (t.reason, t.joint_index, t.joint, t.value, t.limit) == ("torque_limit", 5, JOINT_NAMES[5], 6.0, 5.0)


def test_torque_clamp_config():
    with pytest.raises(SafetyConfigError):
        TorqueClamp(np.zeros(N))
    with pytest.raises(SafetyConfigError):
        TorqueClamp(np.ones(3))


# ------------------------------------------------------------------- pipeline
def test_pipeline_check_state_nominal_and_order(arm, pipeline):
    q = arm.q_centre_rad
    pipeline.check_state(0.0, q, np.zeros(N), 1, 0.0, np.zeros(N))
    pipeline.check_state(0.01, q, np.full(N, 2.0), 2, 0.01)

    bad = q.copy()
    bad[1] = np.nan  # nan must not slip through the limit checks
    with pytest.raises(NonFiniteTrip) as exc:
        pipeline.check_state(0.02, bad, np.zeros(N), 3, 0.02)
    assert (exc.value.array, exc.value.index) == ("q_rad", 1)

    with pytest.raises(MalformedArrayTrip) as exc:
        pipeline.check_state(0.02, q[:6], np.zeros(N), 3, 0.02)
    assert exc.value.shape == (6,) and exc.value.reason == "malformed_array"

    far = q.copy()
    far[2] = arm.q_max_rad[2] + 0.2
    fast = np.zeros(N)
    fast[4] = 13.0
    with pytest.raises(JointLimitTrip):  # limits before velocity
        pipeline.check_state(0.03, far, fast, 4, 0.03)
    with pytest.raises(JointVelocityTrip) as exc:
        pipeline.check_state(0.04, q, fast, 5, 0.04)
    assert exc.value.joint_index == 4
    with pytest.raises(StaleStateTrip):  # stale before limits
        pipeline.check_state(0.10, far, fast, 5, 0.04)
    pipeline.reset()
    pipeline.check_state(0.20, q, np.zeros(N), 6, 0.05, received_s=0.19)  # 10 ms old
    with pytest.raises(StaleStateTrip) as exc:  # received_s reaches the stale-state watchdog
        pipeline.check_state(0.23, q, np.zeros(N), 6, 0.05, np.zeros(N), received_s=0.19)
    assert exc.value.age_s == pytest.approx(0.04)


def test_pipeline_shape_command(arm, pipeline):
    q = arm.q_centre_rad
    z = np.zeros(N)
    kp, kd = np.full(N, 100.0), np.full(N, 2.0)
    q_t = q + 0.1  # 10 N m: clamped on the wrists only
    shaped = pipeline.shape_command(q, z, q_t, z, kp, kd, z)
    np.testing.assert_array_equal(shaped.clamped, [False] * 5 + [True] * 2)
    cmd = shaped.command
    assert isinstance(cmd, PdCommand)
    tau = predicted_pd_torque_nm(q, z, cmd.q_target_rad, cmd.dq_cmd_rad_s, cmd.kp_nm_per_rad,
                                 cmd.kd_nm_s_per_rad, cmd.tau_ff_nm)
    np.testing.assert_allclose(tau, [10.0] * 5 + [5.0] * 2, atol=1e-9)

    neg = kd.copy()
    neg[3] = -1.0
    with pytest.raises(NegativeGainTrip) as exc:
        pipeline.shape_command(q, z, q_t, z, kp, neg, z)
    assert (exc.value.joint_index, exc.value.gain, exc.value.value) == (3, "kd_nm_s_per_rad", -1.0)
    nan_t = q_t.copy()
    nan_t[0] = np.inf
    with pytest.raises(NonFiniteTrip) as exc:
        pipeline.shape_command(q, z, nan_t, z, kp, kd, z)
    assert exc.value.array == "q_target_rad"


def test_pipeline_observation_and_action(pipeline):
    pipeline.check_observation(np.zeros(40))
    pipeline.check_action(np.zeros(N))
    with pytest.raises(NonFiniteTrip):
        pipeline.check_observation(np.array([0.0, np.nan]))
    with pytest.raises(NonFiniteTrip):
        pipeline.check_action(np.array([np.inf] * N))


def test_all_trips_are_safety_trips_with_reason():
    trips = [JointLimitTrip(0, "j", 1.0, 0.5), JointVelocityTrip(0, "j", 5.0, 4.0),
             StaleStateTrip(0.05, 0.03, 1, 0.0), NonFiniteTrip("a", 0, np.nan),
             TorqueLimitTrip(0, "j", 6.0, 5.0), NegativeGainTrip(0, "j", "kp_nm_per_rad", -1.0),
             MalformedArrayTrip("a", (3,), (7,))]
    reasons = [t.reason for t in trips]
    assert len(set(reasons)) == len(reasons)
    for t in trips:
        assert isinstance(t, SafetyTrip) and isinstance(t, Exception)
        d = t.to_dict()
        assert d["reason"] == t.reason and d["message"]
        json.dumps(d)


# ---------------------------------------------------------------- latch, stop
def test_fault_latch():
    latch = FaultLatch()
    assert not latch.active and latch.reason is None
    first = JointVelocityTrip(2, JOINT_NAMES[2], 5.0, 4.0)
    latch.latch_trip(first, now_s=1.5)
    latch.latch_trip(StaleStateTrip(0.05, 0.03, 9, 0.0), now_s=1.6)
    latch.latch("backend_error", {"message": "link down"})
    assert latch.active and latch.reason == "joint_velocity" and latch.count == 3
    assert latch.details["joint"] == JOINT_NAMES[2] and latch.fault.latched_at_s == 1.5
    assert latch.fault.trip is first
    cleared = latch.reset()
    assert cleared.reason == "joint_velocity" and not latch.active and latch.count == 0
    latch.latch("backend_error", {"message": "link down"})
    assert latch.reason == "backend_error" and latch.details == {"message": "link down"}


def test_safe_stop_command(arm):
    q = arm.q_centre_rad
    dq = np.full(N, 1.0)
    cmd = safe_stop_command(q, dq)
    np.testing.assert_array_equal(cmd.q_target_rad, q)
    np.testing.assert_array_equal(cmd.dq_cmd_rad_s, np.zeros(N))
    np.testing.assert_array_equal(cmd.kp_nm_per_rad, np.full(N, SAFE_STOP_KP_NM_PER_RAD))
    np.testing.assert_array_equal(cmd.kd_nm_s_per_rad, np.full(N, SAFE_STOP_KD_NM_S_PER_RAD))
    tau = predicted_pd_torque_nm(q, dq, cmd.q_target_rad, cmd.dq_cmd_rad_s, cmd.kp_nm_per_rad,
                                 cmd.kd_nm_s_per_rad, cmd.tau_ff_nm)
    np.testing.assert_allclose(tau, -SAFE_STOP_KD_NM_S_PER_RAD * dq)  # pure damping at the stop

    g = arm.gravity_torque(q)
    cmd = safe_stop_command(q, dq, kp_nm_per_rad=5.0, kd_nm_s_per_rad=np.arange(N, dtype=float), tau_ff_nm=g)
    np.testing.assert_array_equal(cmd.tau_ff_nm, g)
    assert cmd.kp_nm_per_rad[0] == 5.0 and cmd.kd_nm_s_per_rad[3] == 3.0

    bad = q.copy()
    bad[4] = np.nan  # unknown position: damping only on that joint
    cmd = safe_stop_command(bad, dq)
    assert np.all(np.isfinite(cmd.q_target_rad)) and cmd.kp_nm_per_rad[4] == 0.0
    assert cmd.kd_nm_s_per_rad[4] == SAFE_STOP_KD_NM_S_PER_RAD
    with pytest.raises(SafetyConfigError):
        safe_stop_command(q, dq, kp_nm_per_rad=-1.0)


# ----------------------------------------------------------- import direction
FORBIDDEN = ("torch", "fastapi", "policy_runtime", "training", "service")


@pytest.mark.parametrize("package, also_forbidden", [("safety", ("sim_backend",)), ("sim_backend", ("safety",))])
def test_import_direction(package, also_forbidden):
    """safety/ and sim_backend/ sit below policy_runtime (no imports of it or of torch) and
    beside each other (neither imports the other)."""
    forbidden = FORBIDDEN + also_forbidden
    for path in sorted((REPO / package).glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert name.split(".")[0] not in forbidden, f"{path.name} imports {name}"


def test_clamp_with_negligible_gains_neutralises_the_pd_term():
    """Regression (found by hypothesis in CI): kp ~ 1e-7, kd = 0, tau_ff at the limit."""
    q = np.array([-1.0, 0, 0, 0, 0, 0, 0])
    kp = np.zeros(N)
    kp[0] = 1.1920929e-07
    ff = np.asarray(LIMIT_NM, dtype=float) * 1.0
    res = shape_pd_target(q, np.zeros(N), np.zeros(N), np.zeros(N), kp, np.zeros(N), ff, LIMIT_NM)
    assert not res.unshapeable.any()
    tau = predicted_pd_torque_nm(q, np.zeros(N), res.q_target_rad, res.dq_cmd_rad_s, kp, np.zeros(N), ff)
    assert np.all(np.abs(tau) <= np.asarray(LIMIT_NM) + 1e-9)


def test_fault_latch_notifies_listeners_of_the_first_fault_only():
    from safety.pipeline import FaultLatch

    latch, seen = FaultLatch(), []
    latch.add_listener(seen.append)
    latch.add_listener(lambda f: 1 / 0)  # a failing listener never stops the latch
    latch.latch("stopped", {"while": "idle"})
    latch.latch("joint_limit", {})
    assert [f.reason for f in seen] == ["stopped"] and latch.reason == "stopped" and latch.count == 2
    latch.reset()
    latch.latch("joint_limit", {})
    assert [f.reason for f in seen] == ["stopped", "joint_limit"]
