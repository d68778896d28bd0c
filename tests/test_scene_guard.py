"""A scene change never faults a still arm (issue 25, item 2).

- the runtime guard does not count a still arm's holding jitter as closing in
  (``safety.proximity.CLOSING_SPEED_MIN_M_S``), and still stops an arm that approaches;
- ``PUT /scene`` (and a reach's obstacles) inside the admission margin of the arm's current
  pose is refused with 409 ``obstacle_too_close`` and changes nothing; farther out it is
  accepted and the held arm is not stopped.
"""

import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.collision import CollisionModel, Sphere  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from safety.proximity import GUARD_MARGIN_M, ProximityGuard  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402

ARM = load_arm_model()
HAND = "left_hand_collision"
#: The hold's closing speed on the MuJoCo plant is below this [m/s] (measured: ~1.5e-11 m/s
#: over 2 s of hold at a sphere 3 mm from the hand; the issue saw 4.8e-08 m/s): the
#: guard's threshold (1e-3 m/s) is far above it.
MUJOCO_HOLD_CLOSING_MAX_M_S = 1e-6


def _sphere_below_hand(collision: CollisionModel, q, gap_m: float, radius_m: float = 0.02, name: str = "s") -> dict:
    """A sphere straight below the hand primitive (a sphere: its placement's translation is
    its centre), ``gap_m`` [m] from its surface."""
    hand = dict(collision.placements(q))[HAND].translation
    probe = collision.with_obstacles([Sphere(name, tuple(hand - [0, 0, 0.1]), radius_m)])  # near: not culled
    depth_m = 0.1 - radius_m - _pair_distance(probe, q, name)  # the hand's extent below its centre
    centre = hand - [0, 0, depth_m + radius_m + gap_m]
    for _ in range(5):  # the hand need not be a sphere: close in on the gap along the vertical
        d = _pair_distance(collision.with_obstacles([Sphere(name, tuple(centre), radius_m)]), q, name)
        centre = centre - [0, 0, gap_m - d]
    return {"name": name, "type": "sphere", "radius_m": radius_m, "center_m": centre.tolist()}


def _pair_distance(model: CollisionModel, q, name: str) -> float:
    return float(min(d for d, p in zip(model.distances(q), model.pair_names) if p == (HAND, name)))


# ------------------------------------------------------------------------ the guard
def test_holding_jitter_is_not_closing_in_but_an_approach_is(arm):
    """3 mm from an obstacle (inside the 5 mm margin): a dq that closes the pair at
    4.8e-08 m/s (the issue's jitter) does not trip; 0.05 m/s toward it does."""
    q = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
    base = CollisionModel(arm)
    from arm.collision import primitive_from_dict

    obstacle = primitive_from_dict(_sphere_below_hand(base, q, 0.003))
    model = base.with_obstacles([obstacle])
    d = _pair_distance(model, q, "s")
    assert d == pytest.approx(0.003, abs=1e-6) and d < GUARD_MARGIN_M
    # the joint direction that closes the pair fastest, by central differences [m/rad]
    h = 1e-6
    grad = np.array([(_pair_distance(model, q + h * e, "s") - _pair_distance(model, q - h * e, "s")) / (2 * h)
                     for e in np.eye(7)])
    toward = -grad / np.linalg.norm(grad) ** 2  # closes the pair at 1 m/s per unit
    for speed_m_s, trips in ((4.8e-8, False), (1e-4, False), (0.05, True)):
        guard = ProximityGuard(model.copy())
        trip = guard.check(q, toward * speed_m_s)
        assert (trip is not None) is trips, (speed_m_s, trip)
        if trip is not None:
            assert trip.pair == (HAND, "s") and trip.closing_speed_m_s == pytest.approx(speed_m_s, rel=0.05)
    # moving away is never stopped, however close
    assert ProximityGuard(model.copy()).check(q, -toward * 0.05) is None


def test_the_mujoco_hold_next_to_an_obstacle_inside_the_margin_is_not_stopped(service):
    """The measured hold of the MuJoCo plant (200 ticks of the service's own hold), fed to
    the guard with an obstacle 3 mm from the hand: no trip (before: collision_imminent at
    ~1e-11 m/s)."""
    m, _ = service
    states = []
    read = m.backend.read_state

    def recorded():
        s = read()
        states.append((s.q_rad.copy(), s.dq_rad_s.copy()))
        return s

    m.backend.read_state = recorded
    _hold_ticks(m, 200)
    m.backend.read_state = read
    assert len(states) >= 200 and m.controller.state.value == "holding" and not m.latch.active
    q = states[-1][0]
    from arm.collision import primitive_from_dict

    model = m.collision.with_obstacles([primitive_from_dict(_sphere_below_hand(m.collision, q, 0.003))])
    assert _pair_distance(model, q, "s") < GUARD_MARGIN_M
    k = np.array([i for i, p in enumerate(model.pair_names) if p == (HAND, "s")])
    closing = [float((model.distances_of(qq, k) - model.distances_of(qq + dq * 0.01, k))[0] / 0.01)
               for qq, dq in states[100:]]
    assert max(abs(v) for v in closing) < MUJOCO_HOLD_CLOSING_MAX_M_S, max(closing)
    guard = ProximityGuard(model)
    trips = [guard.check(qq, dq) for qq, dq in states]
    assert not any(trips), next(t for t in trips if t)


# ---------------------------------------------------------------------- the service
@pytest.fixture()
def service(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False))
    m.start()
    yield m, TestClient(create_app(m))
    m.close()


def _hold_ticks(m, n: int) -> None:
    """Let the (lock-step) control thread hold for ``n`` more ticks."""
    t_end = time.monotonic() + 10
    start = m.counters["idle_ticks"] + m.counters["fault_hold_ticks"]
    while m.counters["idle_ticks"] + m.counters["fault_hold_ticks"] < start + n and time.monotonic() < t_end:
        m.controller.wake()
        time.sleep(0.005)


@pytest.mark.parametrize("gap_m", [0.003, 0.010])
def test_put_scene_inside_the_margin_of_the_held_arm_is_refused_and_changes_nothing(service, gap_m):
    m, c = service
    _hold_ticks(m, 5)
    q = m.controller.latest.q_rad
    before = c.put("/scene", json={"obstacles": [{"name": "far", "type": "sphere", "center_m": [0.3, -0.4, 0.9],
                                                 "radius_m": 0.05}]}).json()
    r = c.put("/scene", json={"obstacles": [_sphere_below_hand(m.collision, q, gap_m, name="branch")]})
    assert r.status_code == 409, r.text
    body = r.json()
    assert body["error"] == "obstacle_too_close" and body["obstacle"] == "branch"
    assert body["distance_m"] == pytest.approx(gap_m, abs=1e-4) and body["margin_m"] == m.settings.collision_margin_m
    assert "branch" in body["message"] and "mm" in body["message"]
    assert c.get("/scene").json() == {**before, "obstacles": c.get("/scene").json()["obstacles"]}
    assert [o["name"] for o in c.get("/scene").json()["obstacles"]] == ["far"]
    assert c.get("/scene").json()["version"] == before["version"]
    _hold_ticks(m, 50)
    assert c.get("/state").json()["fault"] is None


def test_put_scene_outside_the_margin_is_accepted_and_the_held_arm_keeps_holding(service):
    m, c = service
    _hold_ticks(m, 5)
    q = m.controller.latest.q_rad
    gap_m = m.settings.collision_margin_m + 0.005
    r = c.put("/scene", json={"obstacles": [_sphere_below_hand(m.collision, q, gap_m, name="branch")]})
    assert r.status_code == 200, r.text
    _hold_ticks(m, 100)  # 1 s of hold
    st = c.get("/state").json()
    assert st["fault"] is None and st["controller_state"] == "holding", st["fault_details"]


def test_a_reach_with_an_obstacle_inside_the_margin_is_refused_before_admission(service):
    m, c = service
    _hold_ticks(m, 5)
    q = m.controller.latest.q_rad
    p, R = ARM.fk(np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]))
    r = c.post("/reach", json={"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(),
                               "obstacles": [_sphere_below_hand(m.collision, q, 0.004, name="leaf")]})
    assert r.status_code == 409 and r.json()["error"] == "obstacle_too_close" and r.json()["obstacle"] == "leaf", r.text
    assert c.get("/scene").json()["obstacles"] == [] and c.get("/trials").json() == []
    _hold_ticks(m, 50)
    assert c.get("/state").json()["fault"] is None
