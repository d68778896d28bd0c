"""Robot health over Zenoh, two processes (issue 13 acceptance): ``g1reach sim`` with its
fault options and ``g1reach serve --backend zenoh``, driven over HTTP only.

Uses the two-process stack of ``tests.test_zenoh_service`` (its module docstring says how
this VM's pauses are told apart from real trips). One stack per test: each emulator plays
a different robot.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from tests.test_zenoh_service import (LONG_OFFSET_RAD, REACH_OFFSET_RAD, START_TIMEOUT_S, STALL_RETRIES, Stack,
                                      _pause_outcome, _reach_body, _tripped_while_idle)

#: Simulated time at which the emulator's elbow reports a winding overheat [s]: after the
#: service is up (10-20 s on this VM) and one short reach.
MOTOR_ERROR_AT_S = 36.0
#: How long before the error the long reach is posted [s]: its admission rolls out a 10 s
#: reach (~1.7 s here idle; in CI the reach was still queued 2 s later, aborted unstarted).
LONG_REACH_LEAD_S = 4.0
#: Longest time from the first LowState carrying the bit to the stop (issue 13) [s].
MOTOR_ERROR_STOP_S = 0.020


def _stack(tmp_path, *args: str) -> Stack:
    s = Stack(tmp_path, tuple(args))
    s.wait_state_fresh(START_TIMEOUT_S)
    return s


def _emulator_time_s(stack: Stack) -> float:
    return stack.emulator.wait_stats(lambda s: True, 5.0)["steps"] * 0.002


def _wait_state(stack: Stack, predicate, timeout_s: float = 10.0) -> dict:
    t_end = time.monotonic() + timeout_s
    while True:
        state = stack.get("/state").json()
        if predicate(state) or time.monotonic() > t_end:
            return state
        time.sleep(0.1)


@pytest.mark.timeout(240)
def test_motor_error_stops_a_running_reach_within_20_ms_and_battery_energy_is_measured(tmp_path):
    with contextlib.closing(_stack(tmp_path, "--motorstate", f"left_elbow_joint=0x200@{MOTOR_ERROR_AT_S}")) as stack:
        stack.ensure_ready(START_TIMEOUT_S)
        # a short reach first: the battery topic's energy beside the model's
        for attempt in range(STALL_RETRIES):
            stack.ensure_ready()
            q = np.asarray(stack.get("/state").json()["q_rad"])
            r = stack.post("/reach?wait=true", json=_reach_body(q + REACH_OFFSET_RAD), timeout=60.0)
            if _tripped_while_idle(r):
                continue
            rec = r.json()
            if _pause_outcome(rec) is None:
                break
            stack.reset_after_gap(f"attempt {attempt}", _pause_outcome(rec))
        assert rec["status"] == "succeeded", rec
        measured = rec["result"]["measured_energy"]
        model_abs = rec["result"]["energy_model_absolute_j"]
        print(f"measured {measured['energy_j']:.3f} J from {measured['samples']} samples "
              f"({measured['mean_interval_s'] * 1e3:.1f} ms apart) vs model absolute {model_abs:.3f} J, "
              f"model net {rec['result']['energy_j']:.3f} J")
        assert measured["source"] == "rt/lf/bmsstate" and measured["samples"] >= 5
        assert measured["mean_interval_s"] == pytest.approx(0.05, rel=0.3)  # the emulator's 20 Hz
        # the model integrates 100 Hz samples of tau_est, the battery the emulator's 500 Hz
        # torque: their phase makes the model's copper term differ by up to ~50 % per trial
        assert measured["energy_j"] == pytest.approx(model_abs, rel=0.5)
        # a long reach running when the elbow reports 0x200
        t_emu = _emulator_time_s(stack)
        assert t_emu < MOTOR_ERROR_AT_S - LONG_REACH_LEAD_S - 1.0, \
            f"the stack took too long to start ({t_emu:.1f} s of emulation)"
        while _emulator_time_s(stack) < MOTOR_ERROR_AT_S - LONG_REACH_LEAD_S:
            time.sleep(0.1)
        stack.ensure_ready()
        q = np.asarray(stack.get("/state").json()["q_rad"])
        body = _reach_body(q + LONG_OFFSET_RAD, position_tolerance_m=0.0005, orientation_tolerance_rad=0.001,
                           timeout_s=10.0)
        r = stack.post("/reach", json=body)
        assert r.status_code == 202, r.text
        tid = r.json()["trial_id"]
        rec = stack.wait_trial(tid, lambda t: t["status"] in ("succeeded", "failed", "aborted"), 20.0)
        assert rec["result"] is not None, f"the reach had not started when the error came: {rec['reason']}"
        print(rec["reason"], rec["result"]["safety_events"])
        assert rec["status"] == "aborted" and rec["reason"] == "winding_overheat", rec["reason"]
        event = next(e for e in rec["result"]["safety_events"] if e["reason"] == "winding_overheat")
        assert event["joint"] == "left_elbow_joint" and event["bits"] == ["winding_overheat"]
        assert event["latency_s"] <= MOTOR_ERROR_STOP_S, event
        state = stack.get("/state").json()
        assert state["fault"] == "winding_overheat" and state["arm_state"] == "faulted"
        elbow = state["health"]["joints"][3]
        assert elbow["motorstate"] == 0x200 and elbow["motorstate_bits"] == ["winding_overheat"]
        metrics = stack.get("/metrics").text
        assert 'g1reach_motorstate{joint="left_elbow_joint"} 512.0' in metrics


def _reset_a_start_up_stale_trip(stack: Stack, label: str) -> None:
    """A real 30 ms stale-state trip while the service starts (this VM pauses a process at
    start-up: about 1 run in 10, on 6eabacd too) latches a fault that refuses every reach
    before the check under test: checked against the link's counted gap, then reset. Any
    other fault fails."""
    fault = stack.get("/state").json()["fault"]
    if fault is None:
        return
    assert fault == "stale_state", fault
    stack.expect_stream_gap("a stale-state fault while released", "late")
    stack.wait_state_fresh(15.0)
    stack.reset()
    print(f"{label}: a stale-state trip while released was reset")


@pytest.mark.timeout(180)
def test_hot_shoulder_refuses_reaches_before_any_motion(tmp_path):
    with contextlib.closing(_stack(tmp_path, "--temperature-c", "left_shoulder_pitch_joint=100")) as stack:
        # the winding cools from 100 degC at ~0.4 K/s (tau 180 s) while the service starts
        state = _wait_state(stack, lambda s: s["health"]["joints"][0].get("measured_winding_c", 0) >= 90.0)
        q0 = np.asarray(state["q_rad"])
        ready = stack.get("/ready")
        assert ready.status_code == 503 and ready.json()["health"]["error"] == "motor_hot"
        _reset_a_start_up_stale_trip(stack, "hot shoulder")
        r = stack.post("/reach", json=_reach_body(q0 + REACH_OFFSET_RAD))
        assert r.status_code == 409, r.text
        body = r.json()
        assert body["error"] == "motor_hot" and body["joint"] == "left_shoulder_pitch_joint", (body, stack.get("/state").json().get("fault"))
        assert 90.0 <= body["temperature_c"] <= 100.0 and body["limit_c"] == 90.0 and body["source"] == "measured"
        assert body["cooled_in_s"] is None or body["cooled_in_s"] > 0
        assert stack.get("/trials").json() == []  # no trial, nothing queued
        time.sleep(0.5)
        np.testing.assert_allclose(stack.get("/state").json()["q_rad"], q0, atol=0.01)  # held where it was
        assert 'g1reach_motor_temperature_celsius{joint="left_shoulder_pitch_joint",sensor="winding",source="measured"}' \
            in stack.get("/metrics").text


@pytest.mark.timeout(180)
def test_another_robot_type_is_not_ready_and_never_engaged(tmp_path):
    with contextlib.closing(_stack(tmp_path, "--mode-machine", "4")) as stack:
        ready = stack.get("/ready")
        body = ready.json()
        assert ready.status_code == 503 and body["checks"]["robot_type"] is False
        assert body["health"]["error"] == "robot_type_mismatch"
        assert (body["health"]["value"], body["health"]["expected"]) == (4, 5)
        # /ready reads the latest sample; the manager records the blocked engage at its next
        # released tick (in CI /state was read before that tick: engage_blocked still None)
        state = _wait_state(stack, lambda s: s.get("engage_blocked") is not None, timeout_s=10.0)
        # the manager sets it only while no fault is latched: a host pause that tripped
        # stale_state first (a fresh-clone CI run, 2026-12-21: 116 ms) is checked and reset, as
        # the other health tests do, then the blocked engage is looked for again
        if state.get("engage_blocked") is None and state.get("fault") is not None:
            _reset_a_start_up_stale_trip(stack, "another robot type")
            state = _wait_state(stack, lambda s: s.get("engage_blocked") is not None, timeout_s=10.0)
        # say which state it was in when it never came
        assert state.get("engage_blocked") is not None, state
        assert state["arm_state"] == "released" and state["engage_blocked"]["value"] == 4, state
        r = stack.post("/engage")
        assert r.status_code == 409 and r.json()["error"] == "robot_type_mismatch"
        r = stack.post("/reach", json=_reach_body(np.asarray(state["q_rad"]) + REACH_OFFSET_RAD))
        assert r.status_code == 409 and r.json()["error"] == "robot_type_mismatch", r.text
        assert stack.tap.commands_since(0.0) == []  # nothing was ever commanded


@pytest.mark.timeout(180)
def test_low_battery_refuses_reaches(tmp_path):
    with contextlib.closing(_stack(tmp_path, "--soc", "10")) as stack:
        state = _wait_state(stack, lambda s: "battery" in s)
        assert state["battery"]["soc_pct"] == 10.0 and state["battery"]["voltage_v"] == pytest.approx(50.4)
        _reset_a_start_up_stale_trip(stack, "low battery")  # a CI run got fault_latched here
        r = stack.post("/reach", json=_reach_body(np.asarray(state["q_rad"]) + REACH_OFFSET_RAD))
        assert r.status_code == 409, r.text
        assert r.json()["error"] == "battery_low" and r.json()["soc_pct"] == 10.0 and r.json()["limit_pct"] == 25.0
