"""The service's default controller is the minimum-energy reach (issue 26): planned at
admission from the measured state, within the request's max_duration_s, settled, and
reported planned against actual; a min-jerk reach that cannot meet the cap is refused."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402

ARM = load_arm_model()
Q_GOAL_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])
Q_OTHER_RAD = np.array([-0.3, 0.5, 0.2, 0.9, 0.1, 0.0, 0.0])


def _body(q, **extra):
    p, R = ARM.fk(np.asarray(q, float))
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), **extra}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    m = TrialManager(load_settings(runs_dir=tmp_path_factory.mktemp("runs"), realtime=False, telemetry=False,
                                   rerun=False))
    m.start()
    try:
        yield TestClient(create_app(m))
    finally:
        m.close()


@pytest.mark.timeout(240)
def test_the_default_reach_is_planned_settled_and_spends_less_than_min_jerk(client):
    """MuJoCo lock-step: the same reach there and back, default against min-jerk."""
    energy = {}
    for ctl in (None, "minjerk"):
        r = client.post("/reach?wait=true", json=_body(Q_OTHER_RAD, controller="minjerk"))
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
        body = _body(Q_GOAL_RAD) if ctl is None else _body(Q_GOAL_RAD, controller=ctl)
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
    r = client.post("/reach?wait=true", json=_body(Q_OTHER_RAD, controller="minjerk"))
    assert r.status_code == 200, r.text
    r = client.post("/reach?wait=true", json=_body(Q_GOAL_RAD, max_duration_s=1.2))
    assert r.status_code == 200, r.text
    rec = r.json()
    assert rec["status"] == "succeeded"
    assert rec["admission"]["min_energy"]["duration_s"] <= 1.2 - 0.3 + 1e-9
    assert rec["result"]["duration"]["max_duration_s"] == 1.2


def test_min_jerk_that_cannot_meet_the_cap_is_refused_and_nothing_moves(client):
    before = client.get("/trials").json()
    r = client.post("/reach", json=_body(Q_OTHER_RAD, controller="minjerk", max_duration_s=0.5))
    assert r.status_code == 422, r.text
    err = r.json()
    assert err["error"] == "duration_infeasible" and err["needed_s"] > 0.5
    assert client.get("/trials").json() == before


def test_a_bad_cap_is_a_validation_error(client):
    for bad in (0.1, -1.0, 100.0, "fast"):
        r = client.post("/reach", json=_body(Q_GOAL_RAD, max_duration_s=bad))
        assert r.status_code == 422, (bad, r.text)
