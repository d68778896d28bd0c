"""The service's default controller is the minimum-energy reach (issue 26): planned at
admission from the measured state, within the request's max_duration_s, settled, and
reported planned against actual; a min-jerk reach that cannot meet the cap is refused."""

from __future__ import annotations

import numpy as np
import pytest

from arm import load_arm_model
from tests.service_helpers import lockstep_client, reachable_body

ARM = load_arm_model()
Q_GOAL_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])
Q_OTHER_RAD = np.array([-0.3, 0.5, 0.2, 0.9, 0.1, 0.0, 0.0])


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with lockstep_client(tmp_path_factory.mktemp("runs")) as c:
        yield c


@pytest.mark.timeout(240)
def test_the_default_reach_is_planned_settled_and_spends_less_than_min_jerk(client):
    """MuJoCo lock-step: the same reach there and back, default against min-jerk."""
    energy = {}
    for ctl in (None, "minjerk"):
        r = client.post("/reach?wait=true", json=reachable_body(Q_OTHER_RAD, controller="minjerk"))
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
        body = reachable_body(Q_GOAL_RAD) if ctl is None else reachable_body(Q_GOAL_RAD, controller=ctl)
        r = client.post("/reach?wait=true", json=body)
        assert r.status_code == 200, r.text
        rec = r.json()
        assert rec["status"] == "succeeded", (rec["reason"], rec.get("result"))
        res = rec["result"]
        assert res["settled"] is not None
        energy[ctl or "default"] = res["settled"]["energy"]["absolute_j"]
        dur = res["duration"]
        assert dur["max_duration_s"] == 3.6 and dur["actual_settled_s"] is not None
        if ctl is None:
            assert rec["controller"] == "min_energy"
            plan = rec["admission"]["min_energy"]
            assert plan["ran"] == "plan" and plan["failure"] is None and plan["solve_s"] > 0
            assert res["min_energy"] == {"ran": "plan", "fallback": None}
            assert dur["planned_settled_s"] <= dur["max_duration_s"] + 1e-9
            assert rec["admission"]["planned_path"]["controller"] == "min_energy"
    assert energy["default"] < energy["minjerk"]


@pytest.mark.timeout(240)
def test_the_request_caps_the_duration(client):
    r = client.post("/reach?wait=true", json=reachable_body(Q_OTHER_RAD, controller="minjerk"))
    assert r.status_code == 200, r.text
    r = client.post("/reach?wait=true", json=reachable_body(Q_GOAL_RAD, max_duration_s=1.2))
    assert r.status_code == 200, r.text
    rec = r.json()
    assert rec["status"] == "succeeded"
    assert rec["admission"]["min_energy"]["duration_s"] <= 1.2 - 0.3 + 1e-9
    assert rec["result"]["duration"]["max_duration_s"] == 1.2


def test_min_jerk_that_cannot_meet_the_cap_is_refused_and_nothing_moves(client):
    before = client.get("/trials").json()
    r = client.post("/reach", json=reachable_body(Q_OTHER_RAD, controller="minjerk", max_duration_s=0.5))
    assert r.status_code == 422, r.text
    err = r.json()
    assert err["error"] == "duration_infeasible" and err["needed_s"] > 0.5
    assert client.get("/trials").json() == before


def test_a_bad_cap_is_a_validation_error(client):
    for bad in (0.1, -1.0, 100.0, "fast"):
        r = client.post("/reach", json=reachable_body(Q_GOAL_RAD, max_duration_s=bad))
        assert r.status_code == 422, (bad, r.text)


#: Service benchmark reach 57 (tests/test_goal_posture.py): a pose whose cheapest posture is
#: not the IK's from the home posture [m], [-].
SWIVEL_P_M = [0.18616, 0.10425, 0.16178]
SWIVEL_WXYZ = [0.87413, -0.31401, -0.36778, -0.04504]


def _state_q(client) -> np.ndarray:
    return np.asarray(client.get("/state").json()["q_rad"], float)


@pytest.mark.timeout(240)
def test_a_seeded_pose_reach_brings_the_arm_back_to_the_named_posture_after_a_swivelled_default_reach(client):
    """The default ends in the cheapest posture of the pose's self-motion; a reach home that
    names the home posture (ik_seed_rad) ends there, one that does not ends in the home
    pose's posture nearest the swivelled one."""
    home = reachable_body(ARM.q_centre_rad, controller="minjerk", ik_seed_rad=ARM.q_centre_rad.tolist())
    assert client.post("/reach?wait=true", json=home).json()["status"] == "succeeded"
    r = client.post("/reach?wait=true", json={"position": SWIVEL_P_M, "orientation": SWIVEL_WXYZ})
    rec = r.json()
    assert r.status_code == 200 and rec["status"] == "succeeded", r.text
    gp = rec["admission"]["min_energy"]["goal_posture"]
    assert gp["why"] == "cheapest" and abs(gp["self_motion_rad"]) > 0.3
    # the arm ends in the chosen posture, not the IK's: settled (5 mm, 1.5 deg at the hand) the
    # joints are within 0.02 rad of it, the two postures farther apart than that
    assert np.max(np.abs(_state_q(client) - np.asarray(gp["q_rad"]))) < 0.02
    assert np.max(np.abs(np.asarray(gp["q_rad"]) - np.asarray(gp["ik_q_rad"]))) > 0.1
    rec = client.post("/reach?wait=true", json=home).json()
    assert rec["status"] == "succeeded"
    assert np.allclose(rec["admission"]["ik_solution_rad"], ARM.q_centre_rad, atol=1e-6)  # the seed solves its pose
    assert np.max(np.abs(_state_q(client) - ARM.q_centre_rad)) < 0.02
    # without the seed, the home pose's posture nearest the swivelled one: not the home posture
    client.post("/reach?wait=true", json={"position": SWIVEL_P_M, "orientation": SWIVEL_WXYZ})
    unseeded = client.post("/reach", json={**home, "ik_seed_rad": None, "dry_run": True}).json()
    assert np.max(np.abs(np.asarray(unseeded["admission"]["ik_solution_rad"]) - ARM.q_centre_rad)) > 0.1


def test_a_default_reach_that_names_its_posture_keeps_it(client):
    r = client.post("/reach", json={"position": SWIVEL_P_M, "orientation": SWIVEL_WXYZ, "dry_run": True,
                                    "ik_seed_rad": ARM.q_centre_rad.tolist()})
    assert r.status_code == 200, r.text
    gp = r.json()["admission"]["min_energy"]["goal_posture"]
    assert gp["why"] == "ik: the request names the posture (ik_seed_rad)" and gp["self_motion_rad"] == 0.0


def test_a_bad_seed_is_refused_and_nothing_moves(client):
    before = client.get("/trials").json()
    q_before = _state_q(client)
    beyond = ARM.q_max_rad + 0.1
    for bad, status in ((beyond.tolist(), 422), ([0.0] * 6, 422), ([0.0] * 6 + ["x"], 422)):
        r = client.post("/reach", json={**reachable_body(Q_GOAL_RAD), "ik_seed_rad": bad})
        assert r.status_code == status, (bad, r.text)
    err = client.post("/reach", json={**reachable_body(Q_GOAL_RAD), "ik_seed_rad": beyond.tolist()}).json()
    assert err["error"] == "malformed" and err["field"] == "ik_seed_rad"
    assert client.get("/trials").json() == before
    assert np.allclose(_state_q(client), q_before, atol=1e-3)
