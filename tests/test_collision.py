"""The collision model, the plant's contacts, collision-aware admission, the scene API and
the runtime proximity guard (issue 12)."""

import json
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.collision import (  # noqa: E402
    Box, Capsule, CollisionModel, CollisionModelError, Sphere, body_collision_path, load_body_collision,
    primitive_from_dict)
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from policy_runtime.driver import SimulatedSession, run_reach
from hw_interface import JointCommand  # noqa: E402
from policy_runtime.controllers import MinJerkController, ReachTarget  # noqa: E402
from policy_runtime.energy import build_power_model  # noqa: E402
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock  # noqa: E402
from policy_runtime.rollout import planned_path  # noqa: E402
from safety.admission import AdmissionError, admit  # noqa: E402
from safety.pipeline import FaultLatch, SafetyPipeline  # noqa: E402
from safety.proximity import CLOSING_SPEED_MIN_M_S, CollisionImminentTrip, ProximityGuard  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from sim_backend.mujoco_backend import MujocoBackend  # noqa: E402
from tests.service_helpers import Q_REACHABLE  # noqa: E402

ARM = load_arm_model()
POWER = build_power_model(ARM)


@pytest.fixture(scope="module")
def cm():
    return CollisionModel(ARM)


def _pose_body(q, **extra):
    p, R = ARM.fk(q)
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), **extra}


def _minjerk_path(q_start, q_goal):
    p, R = ARM.fk(q_goal)
    return planned_path(ARM, POWER, MinJerkController(float(ARM.dq_max_rad_s[0]), 0.01), ReachTarget(p, R, q_goal),
                        LoopConfig(), q_start)


# ------------------------------------------------------------------ the model
def test_the_body_file_carries_its_provenance_and_every_body_of_the_g1():
    raw = json.loads(body_collision_path().read_text())
    assert raw["source"]["package"] == "mjlab==1.6.0" and len(raw["source"]["sha256"]) == 64
    body = load_body_collision()
    names = {p.name for p in body.body}
    for n in ("pelvis_collision", "torso_collision", "head_collision", "left_hip_collision", "right_thigh_collision",
              "left_shin_collision", "right_foot4_collision"):
        assert n in names
    assert {link for link, _ in body.left_arm} <= set(ARM.model.names) | {f.name for f in ARM.model.frames}
    assert len(body.right_chain) == 7 and len(body.right_arm) == 4


def test_a_sphere_beside_the_hand_is_at_its_analytic_distance(cm):
    """Signed distance against the closed form: a ball centred h in front of the middle of one
    of the hand box's faces is h - r_ball away, negative when they overlap (the
    hand is the box bounding the G1's rubber hand, tests/test_hand_volume.py)."""
    q = Q_REACHABLE
    M = dict(cm.placements(q))["left_hand_collision"]
    hand = next(p for link, p in cm.body.left_arm if p.name == "left_hand_collision")
    assert isinstance(hand, Box)
    T = ARM.copy()
    import pinocchio as pin

    pin.forwardKinematics(T.model, T.data, q)
    pin.updateFramePlacements(T.model, T.data)
    oMl = T.data.oMf[T.model.getFrameId("left_wrist_yaw_link")]
    centre = oMl.act(np.array(hand.center_m))
    assert np.allclose(M.translation, centre, atol=1e-9)
    R_box = oMl.rotation @ pin.Quaternion(*hand.orientation_wxyz).toRotationMatrix()
    assert np.allclose(M.rotation, R_box, atol=1e-9)
    for axis in (1, 2):  # the palm's face, the fingers' edge
        normal = R_box[:, axis]
        face = centre + hand.half_extents_m[axis] * normal
        for h, r in ((0.17, 0.03), (0.05, 0.02), (0.01, 0.02)):
            ball = Sphere("ball", face + h * normal, r)
            c = cm.with_obstacles([ball]).clearance(q)
            d = cm.with_obstacles([ball]).distances(q)
            names = cm.with_obstacles([ball]).pair_names
            k = names.index(("left_hand_collision", "ball"))
            assert d[k] == pytest.approx(h - r, abs=1e-6), (axis, h, r)
            assert c.distance_m <= d[k] + 1e-12


def test_primitives_refuse_bad_values_with_their_field():
    with pytest.raises(CollisionModelError) as e:
        primitive_from_dict({"name": "b", "type": "box", "center_m": [0, 0, 0], "half_extents_m": [0.1, 0, 0.1]})
    assert e.value.field == "b.half_extents_m"
    with pytest.raises(CollisionModelError):
        Sphere("s", (0, 0, float("nan")), 0.1)
    with pytest.raises(CollisionModelError):
        Capsule("c", (0, 0, 0), (0, 0, 1), -0.1)
    with pytest.raises(CollisionModelError):
        Box("b", (0, 0, 0), (0.1, 0.1, 0.1), (2.0, 0, 0, 0))
    with pytest.raises(CollisionModelError):
        primitive_from_dict({"name": "x", "type": "cone"})


def test_the_arm_hanging_is_clear_and_an_arm_folded_into_the_chest_is_not(cm):
    hanging = cm.clearance(np.zeros(7))
    assert 0.0 < hanging.distance_m < 0.05 and hanging.pair[1] == "torso_collision"
    inward = cm.clearance(np.array([0.0, -1.5, 0.0, 0.0, 0.0, 0.0, 0.0]))  # shoulder roll into the torso
    assert inward.distance_m < -0.05 and inward.kind == "self" and inward.pair[1] == "torso_collision"


# ------------------------------------------------------------------ the plant
def test_the_plant_stops_an_arm_driven_into_the_torso_and_counts_the_contact(cm):
    be = MujocoBackend()

    def drive(q_t, ticks):
        for _ in range(ticks):
            s = be.read_state()
            be.write_command(JointCommand(np.asarray(q_t, float), np.zeros(7), np.full(7, 40.0), np.full(7, 2.0),
                                          ARM.gravity_torque(s.q_rad)))

    drive(np.zeros(7), 100)
    assert be.contacts == {"substeps": 0, "pairs": {}}
    drive(np.array([0.0, -1.5, 0.0, 0.0, 0.0, 0.0, 0.0]), 200)
    c = be.contacts
    assert c["substeps"] > 100 and "left_shoulder_yaw_collision|torso_collision" in c["pairs"]
    # physical: the arm rests against the torso, where the collision model says contact
    assert -0.005 < cm.clearance(be.read_state().q_rad).distance_m < 0.002
    be.reset(np.zeros(7))
    assert be.contacts["substeps"] == 0


# ------------------------------------------------------------------ admission
def _admit(cm, q_goal, q_start=np.zeros(7), **kw):
    p, R = ARM.fk(q_goal)

    def path(q_ik):
        plan = _minjerk_path(q_start, q_ik)
        return plan.q_rad, plan.dt_s
    return admit(ARM, p, matrix_to_quat_wxyz(R), "pelvis", q_start, collision=cm, path=path, **kw)


def test_a_target_inside_the_torso_is_refused_with_the_pair_and_distance(cm):
    with pytest.raises(AdmissionError) as e:
        admit(ARM, [0.05, 0.02, 0.15], [1, 0, 0, 0], "pelvis", np.zeros(7), collision=cm)
    v = e.value.values
    assert e.value.error == "self_collision" and v["pair"] == ["target", "torso_collision"]
    assert v["distance_m"] < 0 and v["where"] == "target_point"


def test_a_target_behind_the_back_is_refused(cm):
    with pytest.raises(AdmissionError) as e:
        admit(ARM, [-0.15, 0.1, 0.2], [1, 0, 0, 0], "pelvis", np.zeros(7), collision=cm)
    assert e.value.error == "outside_envelope"


def test_a_path_across_the_chest_is_refused_where_it_crosses(cm):
    """From the hand at the left shoulder to one in front of the chest: both ends are clear
    of the body, the joint-space path between them sweeps the hand through the head."""
    q_start = np.array(CHEST_START_Q)
    q_goal = np.array(CHEST_GOAL_Q)
    assert cm.clearance(q_start).distance_m > 0.03 and cm.clearance(q_goal).distance_m > 0.03
    with pytest.raises(AdmissionError) as e:
        _admit(cm, q_goal, q_start)
    v = e.value.values
    assert e.value.error == "self_collision" and v["where"] in ("path", "target")
    if v["where"] == "path":  # where: the step, its time, the hand; why: too close, or closing too fast
        assert 0 < v["step"] < v["steps"] - 1 and len(v["ee_position_m"]) == 3 and v["t_s"] == v["step"] * 0.01
        if v["rule"] == "clearance":
            assert v["distance_m"] < 0.015
        else:
            assert v["rule"] == "approach" and v["closing_speed_m_s"] > 0 and v["predicted_distance_m"] < 0.005


#: Found by sampling configurations with the hand in the envelope (seed 5): from the hand
#: up at the left shoulder (0.10, 0.21, 0.40) m to one in front of the chest centre
#: (0.19, 0.02, 0.19) m; the straight joint-space path (min-jerk's) sweeps the hand
#: through the head, 7 cm deep.
CHEST_START_Q = [-0.98, 0.66, 0.32, -0.92, -1.9, -0.88, -0.35]
CHEST_GOAL_Q = [-1.76, 0.28, -2.05, -0.36, -0.86, 1.11, -0.74]


def test_ik_prefers_a_solution_clear_of_the_body(cm):
    rng = np.random.default_rng(1)
    clear_ok = 0
    for _ in range(5):
        q = rng.uniform(ARM.q_min_rad * 0.6, ARM.q_max_rad * 0.6)
        if cm.clearance(q).distance_m < 0.03 or ARM.fk(q)[0][0] < 0.12:
            continue
        try:
            a = _admit(cm, q)
        except AdmissionError:
            continue
        assert cm.clearance(a.ik.q_rad).distance_m >= 0.015
        clear_ok += 1
    assert clear_ok >= 1


# ------------------------------------------------------------------ the runtime guard
def test_the_guard_stops_an_arm_closing_in_and_lets_a_still_or_retreating_one_be(cm):
    """The upper arm beside the torso (shoulder roll inward: 4.8 mm, under the 5 mm margin):
    held still or rolling outward it is not stopped (an operator can retreat); rolling
    inward it is, naming the pair."""
    guard = ProximityGuard(cm.copy())
    q = np.zeros(7)
    q[1] = -0.1
    assert cm.clearance(q).distance_m < guard.margin_m
    inward, outward = np.zeros(7), np.zeros(7)
    inward[1], outward[1] = -2.0, 2.0
    assert guard.check(q, np.zeros(7)) is None
    assert guard.check(q, outward) is None
    trip = guard.check(q, inward)
    assert isinstance(trip, CollisionImminentTrip) and trip.pair[1] == "torso_collision"
    assert trip.closing_speed_m_s > 0 and trip.kind == "self"
    # clear of the margin, closing fast enough that 0.1 s ahead it would be inside it
    assert isinstance(guard.check(np.zeros(7), inward), CollisionImminentTrip)


def _brute_force_trip(model, q, dq, margin_m, lookahead_s, dt_s=0.01):
    """The guard's rule on every pair (the definition the broad phase must reproduce)."""
    d_now = model.distances(q)
    closing = (d_now - model.distances(q + dq * dt_s)) / dt_s
    predicted = d_now - np.maximum(closing, 0.0) * lookahead_s
    bad = (closing > CLOSING_SPEED_MIN_M_S) & (np.minimum(d_now, predicted) < margin_m)
    if not bad.any():
        return None
    k = int(np.flatnonzero(bad)[np.argmin(predicted[bad])])
    return model.pair_names[k], float(d_now[k]), float(predicted[k])


def test_the_broad_phase_trips_exactly_where_checking_every_pair_does(cm):
    """Random walks through the joint space at random speeds, with a ball in the scene:
    the guard (broad phase, a few exact pairs per tick) and the brute-force rule over all
    pairs give the same trip (pair, distance, predicted distance) at every step, and the
    broad phase computes far fewer pairs on average."""
    from arm.collision import Sphere

    scene = cm.with_obstacles([Sphere("ball", (0.3, 0.25, 0.1), 0.05)])
    guard = ProximityGuard(scene.copy())
    ref = scene.copy()
    rng = np.random.default_rng(7)
    trips, exact = 0, []
    for walk in range(20):
        q = rng.uniform(ARM.q_min_rad, ARM.q_max_rad)
        for step in range(60):
            dq = rng.normal(0.0, 1.5, 7)
            q = np.clip(q + dq * 0.01, ARM.q_min_rad, ARM.q_max_rad)
            got = guard.check(q, dq)
            want = _brute_force_trip(ref, q, dq, guard.margin_m, guard.lookahead_s)
            exact.append(guard.exact_pairs)
            if want is None:
                assert got is None, (walk, step, got)
            else:
                trips += 1
                assert got is not None and tuple(got.pair) == want[0], (walk, step, got, want)
                assert got.distance_m == pytest.approx(want[1], abs=1e-12)
                assert got.predicted_distance_m == pytest.approx(want[2], abs=1e-12)
    print(f"trips {trips}, exact pairs per check {np.mean(exact):.1f} of {len(scene.pair_names)}")
    assert trips > 20  # the walks did come close
    assert np.mean(exact) < 0.5 * len(scene.pair_names), np.mean(exact)


def test_an_obstacle_that_appears_mid_reach_stops_the_arm_before_contact(cm):
    """MuJoCo plant, min-jerk reach; a ball on the planned hand path appears (a branch
    swinging into view) when the arm is 15 cm from it. The guard trips (collision_imminent,
    naming the ball), the safe stop brakes, and no configuration of the measured arm ever
    touches the ball."""
    q0 = np.array([0.3, 0.6, 0.0, 1.2, 0.0, 0.0, 0.0])  # hand low and to the left: a ~1 m/s reach
    plan = _minjerk_path(q0, Q_REACHABLE)
    ball = Sphere("branch", ARM.fk(plan.q_rad[int(0.5 * len(plan.q_rad))])[0], 0.03)
    scene = cm.with_obstacles([ball])
    watch = scene.copy()
    to_ball = np.array([b == "branch" for _, b in watch.pair_names])

    def ball_distance(q):
        return float(watch.distances(q)[to_ball].min())
    be = MujocoBackend()
    be.reset(q0)
    safety = SafetyPipeline.for_arm(ARM, collision=cm.copy())
    seen, appeared = [], []

    def sink(rec):
        seen.append(np.array(rec.q_rad))
        if not appeared and ball_distance(rec.q_rad) <= 0.15:
            appeared.append(rec.tick)
            safety.proximity.set_model(scene.copy())
    loop = ControlLoop(be, ARM, safety, FaultLatch(), POWER, LoopConfig(), SimulatedClock(), sink=sink)
    p, R = ARM.fk(Q_REACHABLE)
    out = run_reach(loop, MinJerkController(float(ARM.dq_max_rad_s[0]), 0.01), ReachTarget(p, R, Q_REACHABLE))
    assert out.status == "aborted" and out.reason == "collision_imminent", out.reason
    assert appeared[0] > 10  # mid-reach, the arm moving
    ev = out.safety_events[0]
    assert ev["pair"][1] == "branch" and ev["kind"] == "obstacle"
    loop.capture_hold(be.read_state().q_rad)
    speeds = []
    for _ in range(150):  # the faulted manager's hold
        be.write_command(loop.fault_hold_command())
        s = be.read_state()
        seen.append(s.q_rad.copy())
        speeds.append(float(np.abs(s.dq_rad_s).max()))
    d = [ball_distance(q) for q in seen]
    assert min(d) > 0.0, f"touched the ball: {min(d):.4f} m"
    assert speeds[-1] < 0.05  # stopped
    print(f"ball appeared at tick {appeared[0]}, guard tripped at {ev['distance_m'] * 1e3:.1f} mm closing at "
          f"{ev['closing_speed_m_s']:.2f} m/s; closest approach {min(d) * 1e3:.1f} mm")


# ------------------------------------------------------------------ the scene API
@pytest.fixture()
def service(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False))
    m.start()
    yield m, TestClient(create_app(m))
    m.close()


def test_a_box_put_across_the_path_refuses_the_reach_and_deleting_it_admits_it(service):
    m, client = service
    body = _pose_body(Q_REACHABLE, controller="minjerk", dry_run=True)
    r = client.post("/reach", json=body)
    assert r.status_code == 200, r.json()
    plan = _minjerk_path(np.asarray(m.controller.latest.q_rad), Q_REACHABLE)
    mid = ARM.fk(plan.q_rad[2 * len(plan.q_rad) // 3])[0]  # across the path, clear of the arm where it stands
    box = {"name": "branch", "type": "box", "center_m": mid.tolist(), "half_extents_m": [0.03, 0.03, 0.03]}
    r = client.put("/scene", json={"obstacles": [box]})
    assert r.status_code == 200, r.text
    assert r.status_code == 200 and [o["name"] for o in r.json()["obstacles"]] == ["branch"]
    assert client.get("/scene").json()["obstacles"][0]["center_m"] == pytest.approx(mid.tolist())
    r = client.post("/reach", json=body)
    assert r.status_code == 422
    err = r.json()
    assert err["error"] == "obstacle_collision" and err["pair"][1] == "branch" and "distance_m" in err
    assert client.delete("/scene/branch").status_code == 200
    assert client.delete("/scene/branch").status_code == 404
    assert client.post("/reach", json=body).status_code == 200


def test_scene_input_is_validated_and_a_bad_request_changes_nothing(service):
    m, client = service
    ok = {"name": "trunk", "type": "capsule", "from_m": [0.5, 0.3, -0.2], "to_m": [0.5, 0.3, 0.6], "radius_m": 0.08}
    assert client.put("/scene", json={"obstacles": [ok]}).status_code == 200
    version = client.get("/scene").json()["version"]
    bad = [
        {"obstacles": [{**ok, "radius_m": -1}]},
        {"obstacles": [{"name": "x", "type": "cone", "center_m": [0, 0, 0]}]},
        {"obstacles": [{**ok, "name": "a b"}]},
        {"obstacles": [ok, ok]},  # duplicate names
        {"obstacles": [{"name": "b", "type": "box", "center_m": [0, 0, 0], "half_extents_m": [0.1, 0.1, 0.1],
                        "orientation_wxyz": [2, 0, 0, 0]}]},
        {"obstacles": [{**ok, "extra": 1}]},
    ]
    for b in bad:
        r = client.put("/scene", json=b)
        assert 400 <= r.status_code < 500, (b, r.json())
    raw = '{"obstacles": [{"name": "s", "type": "sphere", "center_m": [0, 0, NaN], "radius_m": 0.1}]}'
    assert client.put("/scene", content=raw, headers={"content-type": "application/json"}).status_code == 422
    s = client.get("/scene").json()
    assert s["version"] == version and [o["name"] for o in s["obstacles"]] == ["trunk"]


def test_a_reach_carries_its_obstacles_and_they_join_the_scene_only_when_admitted(service):
    m, client = service
    p, _ = ARM.fk(Q_REACHABLE)
    on_target = {"name": "apple_leaf", "type": "sphere", "center_m": p.tolist(), "radius_m": 0.02}
    r = client.post("/reach", json=_pose_body(Q_REACHABLE, obstacles=[on_target]))
    assert r.status_code == 422 and r.json()["error"] == "obstacle_collision"
    assert client.get("/scene").json()["obstacles"] == []  # refused: nothing changed
    aside = {"name": "bin", "type": "box", "center_m": [0.3, 0.5, -0.3], "half_extents_m": [0.1, 0.1, 0.05],
             "ttl_s": 60}
    r = client.post("/reach", json=_pose_body(Q_REACHABLE, obstacles=[aside]), params={"wait": "true"})
    assert r.status_code == 200 and r.json()["status"] == "succeeded", r.json()
    names = [o["name"] for o in client.get("/scene").json()["obstacles"]]
    assert names == ["bin"] and 0 < client.get("/scene").json()["obstacles"][0]["remaining_s"] <= 60


def test_an_obstacle_lapses_after_its_ttl(service):
    import time

    m, client = service
    o = {"name": "hand_of_a_picker", "type": "sphere", "center_m": [0.4, 0.2, 0.4], "radius_m": 0.05, "ttl_s": 0.3}
    client.put("/scene", json={"obstacles": [o]})
    assert len(client.get("/scene").json()["obstacles"]) == 1
    assert any(n[1] == "hand_of_a_picker" for n in m.safety.proximity.model.pair_names)
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end and m.safety.proximity.model.obstacles:
        time.sleep(0.05)
    assert client.get("/scene").json()["obstacles"] == [] and not m.safety.proximity.model.obstacles


def test_a_configured_gripper_volume_replaces_the_hand_and_a_bad_one_refuses_start_up(tmp_path):
    from service.settings import load_settings as load

    gripper = {"name": "gripper", "type": "capsule", "from_m": [0.07, 0.0, 0.0], "to_m": [0.25, 0.0, 0.0],
               "radius_m": 0.06}
    with pytest.raises(Exception) as e:
        load(runs_dir=tmp_path / "runs", hand_volume={**gripper, "radius_m": -0.06})
    assert "radius_m" in str(e.value)
    q = Q_REACHABLE
    bare = CollisionModel(ARM)
    big = CollisionModel(ARM, hand=primitive_from_dict(gripper))
    k = bare.pair_names.index(("left_hand_collision", "torso_collision"))
    assert big.pair_names[k] == ("left_hand_collision", "torso_collision")
    assert big.distances(q)[k] < bare.distances(q)[k]  # a bigger volume comes closer
