"""The default hand volumes hold the G1's own hands (issue 26, deliverable 3b).

The hands as they are: g1.xml's rubber-hand meshes (mjlab 1.6.0 wheel, the Menagerie G1),
carried by ``tests/fixtures/g1_hand_geometry.json`` (written by
``scripts/derive_g1_collision.py``: each mesh's sha256, its vertex bounds and the vertices
extreme along 600 directions, in the wrist yaw link's frame), so that no mjlab is needed
here. Before, the hand primitives were g1.xml's hand capsules, which leave up to 28.8 mm of
the hand out: an admitted envelope target (``scripts/check_hand_geometry.py``, seed 2026)
put the real left hand 7.1 mm into the head; and the right arm's chain stood 0.2 rad off.
Set ``G1REACH_G1_XML`` to mjlab's ``g1.xml`` to check every vertex of the meshes as well.
"""

import json
import os
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
import pytest

from arm import load_arm_model
from arm.collision import HAND_GEOM, Box, Capsule, CollisionModel, Sphere, load_body_collision, primitive_from_dict
from safety.admission import COLLISION_MARGIN_M

FIXTURE = Path(__file__).parent / "fixtures" / "g1_hand_geometry.json"
FACTS = json.loads(FIXTURE.read_text())
HANDS = FACTS["hands"]
MARGIN_M = FACTS["margin_m"]
#: The fixture's points are the mesh's vertices rounded to 10 um, the JSON's numbers to 1 um [m].
ROUNDING_M = 2e-5
#: The IK solution of the admitted target 168 of ``check_hand_geometry.py`` (seed 2026, the
#: old capsule hand: 18.3 mm clear; the real hand 7.1 mm into the head by MuJoCo) [rad].
Q_HAND_IN_HEAD = np.array([-1.049189, -0.105993, -0.344173, -0.655668, -0.120357, 0.101388, -0.22431])

ARM = load_arm_model()


def depth_m(prim, P: np.ndarray) -> np.ndarray:
    """How deep inside ``prim`` each point of P (its frame) is [m], (n,); negative outside."""
    P = np.asarray(P, dtype=float)
    if isinstance(prim, Sphere):
        return prim.radius_m - np.linalg.norm(P - np.array(prim.center_m), axis=1)
    if isinstance(prim, Capsule):
        a, b = np.array(prim.from_m), np.array(prim.to_m)
        ab = b - a
        t = np.clip((P - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
        return prim.radius_m - np.linalg.norm(P - (a + t[:, None] * ab), axis=1)
    assert isinstance(prim, Box)
    R = pin.Quaternion(*prim.orientation_wxyz).toRotationMatrix()
    local = (P - np.array(prim.center_m)) @ R
    return np.min(np.array(prim.half_extents_m) - np.abs(local), axis=1)


def shipped_hands(body=None) -> dict:
    body = body or load_body_collision()
    return {p.name: (link, p) for link, p in body.left_arm + body.right_arm if p.name in HANDS}


def test_the_fixture_is_the_shipped_files_source():
    body = load_body_collision()
    assert FACTS["format"] == "g1reach.hand-geometry/1"
    assert FACTS["source"]["sha256"] == body.source["sha256"]
    assert set(HANDS) == {"left_hand_collision", "right_hand_collision"}
    for name, (link, prim) in shipped_hands(body).items():
        facts = HANDS[name]
        assert len(facts["sha256"]) == 64 and facts["file"].endswith(".STL") and facts["link"] == link
        # the fixture's primitive is the one shipped (one derivation run wrote both)
        assert primitive_from_dict(facts["primitive"]) == prim
        # the support points are the mesh's own extremes: its bounds, to the rounding
        S = np.array(facts["support_points_m"])
        assert len(S) > 500
        assert np.allclose(S.min(0), facts["vertex_min_m"], atol=ROUNDING_M)
        assert np.allclose(S.max(0), facts["vertex_max_m"], atol=ROUNDING_M)
        assert facts["support_outside_m"] < MARGIN_M


@pytest.mark.parametrize("name", ["left_hand_collision", "right_hand_collision"])
def test_the_shipped_hand_volume_holds_the_hand_with_its_margin(name):
    """Every support point of the hand mesh lies inside the shipped primitive by the
    derivation's margin (2 mm): the primitive, being convex, holds the mesh's hull less the
    fixture's ``support_outside_m`` (< 1 mm). The old capsule left 28.8 mm out."""
    _, prim = shipped_hands()[name]
    d = depth_m(prim, HANDS[name]["support_points_m"])
    worst = int(np.argmin(d))
    assert d[worst] >= MARGIN_M - ROUNDING_M, (
        f"{name}: support point {HANDS[name]['support_points_m'][worst]} is {1e3 * d[worst]:.1f} mm deep "
        f"(negative: outside; {np.sum(d < 0)} of {len(d)} outside)")


def test_the_collision_model_places_the_hand_box_where_the_analytic_check_assumes():
    """The same points through arm.collision's own geometry (coal, at a reach pose): each
    support point's signed distance to the placed hand is minus its analytic depth."""
    cm = CollisionModel(ARM)
    q = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
    placed = dict(cm.placements(q))
    pin.updateFramePlacements(cm.model, cm.data)
    point = coal.Sphere(1e-9)
    for name, (link, prim) in shipped_hands().items():
        oMl = cm.data.oMf[cm.model.getFrameId(link)]
        gid = cm.geometry.getGeometryId(name)
        shape, M = cm.geometry.geometryObjects[gid].geometry, placed[name]
        S = np.array(HANDS[name]["support_points_m"])[::25]
        expected = depth_m(prim, S)
        for p, e in zip(S, expected):
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            got = coal.distance(point, coal.Transform3s(np.eye(3), oMl.act(p)), shape,
                                coal.Transform3s(M.rotation, M.translation), req, res)
            assert got == pytest.approx(-e, abs=1e-6), (name, p)


def test_the_right_hand_is_where_the_source_model_puts_it():
    """The right arm's chain places its wrist yaw link (and so the right hand's box) where
    g1.xml does: at its default pose and at random ones (before, the chain's root held the
    standing keyframe's shoulder pitch, which its joint then added again: 0.2 rad too far
    forward: the right wrist 76 mm off at the default pose)."""
    cm = CollisionModel(ARM)
    fid = cm.model.getFrameId("right_wrist_yaw_link")
    poses = FACTS["right_wrist_yaw_link_poses"]["poses"]
    assert np.allclose(poses[0]["q_right_rad"], load_body_collision().right_default_q_rad)
    for pose in poses:
        cm.placements(np.zeros(7), np.array(pose["q_right_rad"]))
        pin.updateFramePlacements(cm.model, cm.data)
        M = cm.data.oMf[fid]
        np.testing.assert_allclose(M.translation, pose["position_m"], atol=1e-5)
        np.testing.assert_allclose(M.rotation.ravel(), pose["rotation"], atol=1e-5)


def test_the_pose_that_put_the_real_hand_into_the_head_is_refused():
    """At the admitted-before configuration the hand's own points lie inside the head's
    sphere; the shipped collision model sees the hand within the admission margin."""
    body = load_body_collision()
    head = next(p for p in body.body if p.name == "head_collision")
    p_ee, R_ee = ARM.fk(Q_HAND_IN_HEAD)  # the wrist yaw link in the pelvis frame
    hand_in_pelvis = np.array(HANDS[HAND_GEOM]["support_points_m"]) @ R_ee.T + p_ee
    assert depth_m(head, hand_in_pelvis).max() > 0.005  # the real hand is > 5 mm into the head
    c = CollisionModel(ARM, body).clearance(Q_HAND_IN_HEAD)
    assert c.distance_m < COLLISION_MARGIN_M and c.pair == (HAND_GEOM, "head_collision"), c


def test_a_configured_hand_volume_still_replaces_the_default():
    gripper = primitive_from_dict({"name": "gripper", "type": "capsule", "from_m": [0.07, 0.0, 0.0],
                                   "to_m": [0.25, 0.0, 0.0], "radius_m": 0.06})
    cm = CollisionModel(ARM, hand=gripper)
    shape = cm.geometry.geometryObjects[cm.geometry.getGeometryId(HAND_GEOM)].geometry
    assert isinstance(shape, coal.Capsule) and shape.radius == pytest.approx(0.06)
    default = CollisionModel(ARM).geometry
    assert isinstance(default.geometryObjects[default.getGeometryId(HAND_GEOM)].geometry, coal.Box)


@pytest.mark.skipif(not os.environ.get("G1REACH_G1_XML"), reason="G1REACH_G1_XML (mjlab's g1.xml) not set")
def test_every_vertex_of_the_source_meshes_is_inside_with_the_margin():
    import hashlib

    import mujoco

    xml = Path(os.environ["G1REACH_G1_XML"])
    assert hashlib.sha256(xml.read_bytes()).hexdigest() == FACTS["source"]["sha256"]
    m = mujoco.MjModel.from_xml_path(str(xml))
    for name, (link, prim) in shipped_hands().items():
        mid, b = m.mesh(HANDS[name]["mesh"]).id, m.body(link).id
        (g,) = [g for g in range(m.ngeom) if m.geom_dataid[g] == mid and m.geom_bodyid[g] == b
                and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
        a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        P = m.mesh_vert[a:a + n].astype(float) @ R.reshape(3, 3).T + m.geom_pos[g]
        assert n == HANDS[name]["vertices"]
        assert depth_m(prim, P).min() >= MARGIN_M - 2e-6, name
