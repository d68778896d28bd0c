"""A lock-step (simulated-clock) service holds a faulted arm until it is at rest, as a real-time
one does at every tick, so an operator's reset after a guard stop does not meet a frozen,
still-moving arm and trip again (policy_runtime.manager.LOCKSTEP_FAULT_HOLD_S)."""

from __future__ import annotations

import time
import numpy as np
import pytest

from arm import load_arm_model
from tests.service_helpers import lockstep_client, reachable_body

ARM = load_arm_model()
#: Envelope target 62 of seed 2026 (``benchmarks/bench_energy_service.py``) [m], [-]: min-jerk's
#: straight path from home brings the upper arm to the torso; the proximity guard stops it
#: 17 mm away, closing at 0.13 m/s (measured).
TARGET_P_M = [0.27619, 0.13095, 0.05593]
TARGET_WXYZ = [0.92974, -0.22214, 0.23300, 0.17875]
#: "At rest" for the test [rad/s]: the settle detector's speed bar (policy_runtime.settle, 0.05)
AT_REST_RAD_S = 0.05


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with lockstep_client(tmp_path_factory.mktemp("runs")) as c:
        yield c


@pytest.mark.timeout(240)
def test_after_a_guard_stop_the_arm_comes_to_rest_and_a_reset_holds(client):
    home = reachable_body(ARM.q_centre_rad, controller="minjerk", ik_seed_rad=ARM.q_centre_rad.tolist())
    assert client.post("/reach?wait=true", json=home).json()["status"] == "succeeded"
    rec = client.post("/reach?wait=true", json={"position": TARGET_P_M, "orientation": TARGET_WXYZ,
                                                "controller": "minjerk"}).json()
    assert rec["status"] == "aborted" and rec["reason"] == "collision_imminent", rec.get("reason")
    # the faulted arm is held until it is still (frozen at the trip's speed before the fix)
    deadline, dq = time.monotonic() + 30.0, np.inf
    while time.monotonic() < deadline:
        s = client.get("/state").json()
        dq = float(np.max(np.abs(s["dq_rad_s"])))
        if s["fault"] is not None and dq < AT_REST_RAD_S:
            break
        time.sleep(0.05)
    assert dq < AT_REST_RAD_S, dq
    assert client.post("/reset").status_code == 200
    r = client.post("/engage")
    assert r.status_code == 200, r.text
    time.sleep(0.2)
    assert client.get("/state").json()["fault"] is None
    assert client.post("/reach?wait=true", json=home).json()["status"] == "succeeded"
