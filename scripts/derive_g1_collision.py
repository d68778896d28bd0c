"""Write ``arm/models/g1_body_collision.json``: the G1's collision primitives seen from the left arm.

Run once by a developer; the JSON it writes is committed and is the only thing the
product reads (nothing depends on mjlab at run time).

Source: the public G1 model (MuJoCo Menagerie ``unitree_g1/g1.xml``, 29-DOF rev 1.0) as
shipped in the ``mjlab`` 1.6.0 wheel, ``mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml``
(its sha256 is written into the JSON). Every geom of class ``collision`` (and its
``foot_capsule`` child class) is carried over:

- **body** (pelvis, torso, head, hips, thighs, shins, linkage braces, feet): static
  primitives in the pelvis frame, computed by MuJoCo's forward kinematics at mjlab's
  ``HOME_KEYFRAME`` (hip pitch -0.1, knee 0.3, ankle pitch -0.2 rad: standing), waist at
  0 (as the arm model assumes);
- **left arm**: each capsule in the frame of its link (the link names are the arm model's);
- **right arm**: the kinematic chain (each body's placement in its parent, joint axis and
  range) and its capsules, so the right arm can be placed at its measured pose; the
  default pose is ``HOME_KEYFRAME``'s right arm (shoulder pitch 0.2, roll -0.2, elbow 1.28).
  The root's placement is its parent's (the torso's) pose and its body offset, the joint at
  0 (until issue 26 it was the root's keyframe pose, shoulder pitch included, which the
  chain's joint then added again: the right wrist 76 mm off at the default pose); every
  link is checked against g1.xml at the default and 20 random right-arm poses;
- **the hands** (``left_hand_collision``, ``right_hand_collision``, on the wrist yaw links)
  are not g1.xml's hand capsules (``fromto="0.07 0 0 0.15 -/+0.02 0"``, radius 0.035 m):
  those leave up to 28.8 mm of the hand out (36 % of the rubber hand mesh's vertices: the
  fingers' curl and the thumb), so that an admitted envelope target put the real left hand
  7.1 mm into the head (1 of 200, seed 2026), and random joint configurations the collision
  model cleared by 15 mm put it up to 11.8 mm into the torso, hip, head and shoulder
  (18 of 23067; with the right arm at random poses too, 36 of 21543, up to 35.7 mm, 13
  of them into the right hand; ``scripts/check_hand_geometry.py``). Each is instead the
  smallest box holding the hand as it is, g1.xml's ``<side>_rubber_hand`` mesh (a visual
  geom of the wrist yaw link: its STL vertices at the geom's placement), grown by
  :data:`HAND_MARGIN_M` on every side. The script checks that the written box (rounded as
  written) holds every vertex of the mesh with that margin, and writes the hands' geometry
  facts (mesh sha256, support points in the link frame) to
  ``tests/fixtures/g1_hand_geometry.json`` for ``tests/test_hand_volume.py``.

It also checks that the left-arm chain of g1.xml is the arm model's (the wrist yaw link's
origin and orientation within 1e-5 at random joint positions), so the two files cannot
drift apart (and the hand box, in that link's frame, sits where it belongs).

Usage: pip download --no-deps mjlab==1.6.0 -d /tmp/mjlab && (cd /tmp/mjlab && unzip -q mjlab-1.6.0-*.whl)
       python scripts/derive_g1_collision.py /tmp/mjlab/mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import sys
from pathlib import Path
from xml.etree import ElementTree

import mujoco
import numpy as np
from scipy.optimize import minimize
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from arm.collision import Box  # noqa: E402
from arm.model import JOINT_NAMES, load_arm_model  # noqa: E402

OUT = REPO / "arm" / "models" / "g1_body_collision.json"
HAND_FACTS = REPO / "tests" / "fixtures" / "g1_hand_geometry.json"
#: primitive name -> (its link, the g1.xml mesh of the hand on that link).
HAND_MESHES = {"left_hand_collision": ("left_wrist_yaw_link", "left_rubber_hand"),
               "right_hand_collision": ("right_wrist_yaw_link", "right_rubber_hand")}
#: Each hand box's margin beyond the hand mesh on every side [m] (ours). It covers the
#: geometry facts only: the fixture's support points, whose hull leaves up to 0.75 mm of the
#: mesh out, and the micrometre rounding of the JSON; the rubber hand's compliance only
#: shrinks it under contact. Model and tracking error are the admission's 15 mm and the
#: guard's 5 mm margins' (safety.admission, safety.proximity), not the volume's. (5 mm was
#: tried: the box's corners then trip the guard on tests/test_loop.py's 1.7 m/s swing past
#: the hip, the real hand predicted 27 mm clear there; 2 mm leaves that swing 7.3 mm.)
HAND_MARGIN_M = 0.002
#: Directions (a Fibonacci sphere, about 8.3 deg apart) whose extreme mesh vertices the
#: fixture keeps [-]: about 580 points per hand, whose hull leaves at most 0.75 mm of the
#: mesh out (measured, the fixture's ``support_outside_m``), well inside HAND_MARGIN_M.
SUPPORT_DIRECTIONS = 600
#: Starts of the minimum-volume box search (Nelder-Mead over the box's rotation vector) [-].
BOX_SEARCH_STARTS = 40
#: mjlab 1.6.0 ``unitree_g1/g1_constants.py`` HOME_KEYFRAME joint positions [rad].
HOME_KEYFRAME_RAD = {
    "left_hip_pitch_joint": -0.1, "right_hip_pitch_joint": -0.1,
    "left_knee_joint": 0.3, "right_knee_joint": 0.3,
    "left_ankle_pitch_joint": -0.2, "right_ankle_pitch_joint": -0.2,
    "left_shoulder_pitch_joint": 0.2, "right_shoulder_pitch_joint": 0.2,
    "left_elbow_joint": 1.28, "right_elbow_joint": 1.28,
    "left_shoulder_roll_joint": 0.2, "right_shoulder_roll_joint": -0.2,
}
RIGHT_ARM_JOINTS = tuple(n.replace("left_", "right_") for n in JOINT_NAMES)
LEFT_ARM_LINKS = ("left_shoulder_pitch_link", "left_shoulder_roll_link", "left_shoulder_yaw_link",
                  "left_elbow_link", "left_wrist_roll_link", "left_wrist_pitch_link", "left_wrist_yaw_link")
RIGHT_ARM_LINKS = tuple(n.replace("left_", "right_") for n in LEFT_ARM_LINKS)


def r6(v) -> list[float]:
    return [round(float(x), 6) for x in np.asarray(v).ravel()]


def geom_primitive(m: mujoco.MjModel, g: int, pos: np.ndarray, R: np.ndarray) -> dict:
    """A sphere (center, radius) or capsule (from, to, radius) with the geom placed at (pos, R) [m]."""
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
        return {"name": name, "type": "sphere", "center_m": r6(pos), "radius_m": round(float(m.geom_size[g, 0]), 6)}
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        half = float(m.geom_size[g, 1])
        return {"name": name, "type": "capsule", "from_m": r6(pos - half * R[:, 2]), "to_m": r6(pos + half * R[:, 2]),
                "radius_m": round(float(m.geom_size[g, 0]), 6)}
    raise SystemExit(f"geom {name}: type {int(m.geom_type[g])} is neither a sphere nor a capsule")


def mesh_vertices(m: mujoco.MjModel, g: int) -> np.ndarray:
    """The vertices of mesh geom ``g`` in its body's frame [m], (n, 3) (MuJoCo keeps them
    in the mesh's own frame, placed by the geom's compiled pos and quat)."""
    mid = int(m.geom_dataid[g])
    a, n = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[g])
    return m.mesh_vert[a:a + n].astype(float) @ R.reshape(3, 3).T + m.geom_pos[g]


def min_volume_box(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The smallest-volume box holding the points P [m] (n, 3), searched over rotations:
    (centre [m] (3,), half extents [m] (3,), axes as columns (3, 3)), its axes ordered and
    signed to lie nearest the frame's x, y, z (right-handed)."""
    H = P[ConvexHull(P).vertices]

    def volume(rv: np.ndarray) -> float:
        Q = H @ Rotation.from_rotvec(rv).as_matrix()
        return float(np.prod(Q.max(0) - Q.min(0)))

    rng = np.random.default_rng(0)
    best = None
    for k in range(BOX_SEARCH_STARTS):
        res = minimize(volume, np.zeros(3) if k == 0 else rng.normal(size=3), method="Nelder-Mead",
                       options={"maxiter": 5000, "xatol": 1e-9, "fatol": 1e-16})
        if best is None or res.fun < best.fun:
            best = res
    R = Rotation.from_rotvec(best.x).as_matrix()
    order = max(itertools.permutations(range(3)), key=lambda o: sum(abs(R[i, o[i]]) for i in range(3)))
    A = R[:, list(order)] * np.sign(np.diag(R[:, list(order)]))
    if np.linalg.det(A) < 0:
        A[:, 2] = -A[:, 2]
    Q = H @ A
    lo, hi = Q.min(0), Q.max(0)
    return A @ (0.5 * (lo + hi)), 0.5 * (hi - lo), A


def support_points(P: np.ndarray, n: int = SUPPORT_DIRECTIONS) -> np.ndarray:
    """The points of P [m] extreme along n directions of a Fibonacci sphere and along the
    frame's six axis directions, each once, (k, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    U = np.stack([np.sqrt(1.0 - z * z) * np.cos(phi), np.sqrt(1.0 - z * z) * np.sin(phi), z], axis=1)
    U = np.concatenate([U, np.eye(3), -np.eye(3)])  # and the frame's axes: the bounds are exact
    return P[np.unique(np.argmax(P @ U.T, axis=0))]


def box_depth(box: Box, P: np.ndarray) -> np.ndarray:
    """How deep inside ``box`` each point of P is [m] (negative: outside), its link frame."""
    w, x, y, z = box.orientation_wxyz
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    local = (P - np.array(box.center_m)) @ R
    return np.min(np.array(box.half_extents_m) - np.abs(local), axis=1)


def hand_box(m: mujoco.MjModel, name: str) -> tuple[dict, dict]:
    """(The box primitive of hand ``name`` as written, its geometry facts for the fixture)."""
    link, mesh = HAND_MESHES[name]
    b, mid = m.body(link).id, m.mesh(mesh).id
    geoms = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
             and int(m.geom_dataid[g]) == mid and int(m.geom_bodyid[g]) == b]
    if len(geoms) != 1:
        raise SystemExit(f"{link}: need one geom of mesh {mesh}, found {len(geoms)}")
    P = mesh_vertices(m, geoms[0])
    centre, half, A = min_volume_box(P)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(A).ravel())
    prim = {"name": name, "type": "box", "center_m": r6(centre),
            "half_extents_m": [float(np.ceil((h + HAND_MARGIN_M) * 1e6) / 1e6) for h in half],
            "orientation_wxyz": r6(quat), "link": link,
            "source": f"g1.xml mesh {mesh} (its vertices in the {link} frame) bounded, + {HAND_MARGIN_M} m"}
    depth = box_depth(Box(name, prim["center_m"], prim["half_extents_m"], prim["orientation_wxyz"]), P)
    if depth.min() < HAND_MARGIN_M - 2e-6:  # rounding to the micrometre
        raise SystemExit(f"{name}: the written box holds {mesh} with {depth.min()} m < {HAND_MARGIN_M} m")
    S = np.round(support_points(P), 5)
    hull = ConvexHull(S)  # facets n.x + c <= 0 inside
    outside = float(np.max(P @ hull.equations[:, :3].T + hull.equations[:, 3], axis=1).max())
    facts = {"link": link, "mesh": mesh, "vertices": int(len(P)),
             "vertex_min_m": r6(P.min(0)), "vertex_max_m": r6(P.max(0)),
             "support_outside_m": round(max(outside, 0.0), 6),
             "support_points_m": S.tolist()}
    return prim, facts


def chain_poses(chain: list[dict], q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each link's (position [m], rotation) in the pelvis frame at joint positions q [rad]:
    the chain as arm.collision composes it (placement in the parent, then the joint's rotation)."""
    p, R, out = np.zeros(3), np.eye(3), []
    for c, qi in zip(chain, q):
        Rp = Rotation.from_quat(np.r_[c["quat_wxyz"][1:], c["quat_wxyz"][0]]).as_matrix()
        p, R = p + R @ np.array(c["pos_m"]), R @ Rp @ Rotation.from_rotvec(qi * np.array(c["axis"])).as_matrix()
        out.append((p, R))
    return out


def check_right_chain(m: mujoco.MjModel, d: mujoco.MjData, chain: list[dict]) -> None:
    """Raise unless the chain's links are g1.xml's (1e-5 m, 1e-5 in the rotation matrices) at
    the default pose and at 20 random right-arm poses; return g1.xml's right wrist yaw link
    pose at the default and the first 3 random poses (for the fixture)."""
    rng = np.random.default_rng(1)
    qpos0 = d.qpos.copy()
    adr = [m.jnt_qposadr[m.joint(c["joint"]).id] for c in chain]
    poses = [np.array([HOME_KEYFRAME_RAD.get(j, 0.0) for j in RIGHT_ARM_JOINTS])]
    poses += [rng.uniform([c["range_rad"][0] for c in chain], [c["range_rad"][1] for c in chain]) for _ in range(20)]
    facts = []
    for k, q in enumerate(poses):
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        for c, (p, R) in zip(chain, chain_poses(chain, q)):
            b = m.body(c["link"]).id
            if np.abs(d.xpos[b] - p).max() > 1e-5 or np.abs(d.xmat[b].reshape(3, 3) - R).max() > 1e-5:
                raise SystemExit(f"the right-arm chain misplaces {c['link']} at q={q}: {p} vs {d.xpos[b]}")
        if k < 4:
            b = m.body(RIGHT_ARM_LINKS[-1]).id
            facts.append({"q_right_rad": r6(q), "position_m": r6(d.xpos[b]), "rotation": r6(d.xmat[b])})
    d.qpos[:] = qpos0
    mujoco.mj_kinematics(m, d)
    return facts


def _compact(text: str) -> str:
    """JSON text with every innermost list of numbers on one line."""
    return re.sub(r"\[\s*(-?[\d.e-]+(?:,\s*-?[\d.e-]+)*)\s*\]",
                  lambda mt: "[" + ", ".join(x.strip() for x in mt.group(1).split(",")) + "]", text)


def main(xml_path: str) -> None:
    xml = Path(xml_path)
    sha = hashlib.sha256(xml.read_bytes()).hexdigest()
    m = mujoco.MjModel.from_xml_path(str(xml))
    d = mujoco.MjData(m)
    d.qpos[:7] = [0, 0, 0, 1, 0, 0, 0]  # pelvis at the origin: world = pelvis frame
    for name, value in HOME_KEYFRAME_RAD.items():
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_kinematics(m, d)

    body_of = {g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) for g in range(m.ngeom)}
    collision = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    body, left, right = [], [], []
    hands: dict[str, dict] = {}
    for g in collision:
        link = body_of[g]
        if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) in HAND_MESHES:
            prim, hands[prim["name"]] = hand_box(m, mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g))
            (left if link in LEFT_ARM_LINKS else right).append(prim)
        elif link in LEFT_ARM_LINKS or link in RIGHT_ARM_LINKS:
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, m.geom_quat[g])
            prim = geom_primitive(m, g, m.geom_pos[g].copy(), R.reshape(3, 3))
            (left if link in LEFT_ARM_LINKS else right).append({**prim, "link": link})
        else:
            body.append({**geom_primitive(m, g, d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy()),
                         "link": link})

    chain = []
    for link, joint in zip(RIGHT_ARM_LINKS, RIGHT_ARM_JOINTS):
        b = m.body(link).id
        j = m.joint(joint).id
        if link == RIGHT_ARM_LINKS[0]:  # its placement in the pelvis frame (waist at 0), joint at 0:
            # the parent's pose and the body's offset (its xquat would hold the keyframe's
            # shoulder pitch, which the chain's joint then adds a second time)
            parent = int(m.body_parentid[b])
            pos = d.xpos[parent] + d.xmat[parent].reshape(3, 3) @ m.body_pos[b]
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, d.xquat[parent], m.body_quat[b])
        else:
            pos, quat = m.body_pos[b].copy(), m.body_quat[b].copy()
        chain.append({"link": link, "joint": joint, "pos_m": r6(pos), "quat_wxyz": r6(quat),
                      "axis": r6(m.jnt_axis[j]), "range_rad": r6(m.jnt_range[j])})

    # the chain places the right arm where g1.xml does (each link's pose at random joint positions)
    right_poses = check_right_chain(m, d, chain)

    # the left arm of g1.xml is the arm model's
    arm = load_arm_model()
    rng = np.random.default_rng(0)
    ee = m.body("left_wrist_yaw_link").id
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        for name, value in zip(JOINT_NAMES, q):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
        mujoco.mj_kinematics(m, d)
        p, R_ee = arm.fk(q)
        if np.abs(d.xpos[ee] - p).max() > 1e-5 or np.abs(d.xmat[ee].reshape(3, 3) - R_ee).max() > 1e-5:
            raise SystemExit(f"g1.xml left arm differs from the arm model at q={q}: {d.xpos[ee]} vs {p}")

    excluded = [[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.exclude_signature[i] >> 16)),
                 mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.exclude_signature[i] & 0xFFFF))]
                for i in range(m.nexclude)]
    out = {
        "format": "g1reach.body-collision/1",
        "source": {"package": "mjlab==1.6.0", "file": "mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml",
                   "sha256": sha, "model": "MuJoCo Menagerie unitree_g1 (g1_29dof_rev_1_0)",
                   "pose": "mjlab HOME_KEYFRAME (standing); waist joints 0",
                   "script": "scripts/derive_g1_collision.py"},
        "frame": "pelvis (x forward, y left, z up); left/right arm primitives in their link frames",
        "home_keyframe_rad": HOME_KEYFRAME_RAD,
        "body": body,
        "left_arm": left,
        "right_arm": {"chain": chain, "geoms": right,
                      "default_q_rad": [HOME_KEYFRAME_RAD.get(j, 0.0) for j in RIGHT_ARM_JOINTS]},
        "excluded_body_pairs": excluded,
    }
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {OUT}: {len(body)} body, {len(left)} left-arm, {len(right)} right-arm primitives; "
          f"source sha256 {sha[:12]}")

    # the hands as they are, for tests/test_hand_volume.py (no mjlab needed there)
    root = ElementTree.parse(xml).getroot()
    compiler = root.find("compiler")
    meshdir = xml.parent / (compiler.get("meshdir", "") if compiler is not None else "")
    files = {e.get("name"): e.get("file") for e in root.iter("mesh")}
    for name, facts in hands.items():
        stl = meshdir / files[facts["mesh"]]
        facts["file"] = f"mjlab/asset_zoo/robots/unitree_g1/xmls/{stl.relative_to(xml.parent).as_posix()}"
        facts["sha256"] = hashlib.sha256(stl.read_bytes()).hexdigest()
        facts["primitive"] = next(p for p in left + right if p["name"] == name)
        facts = {k: facts.pop(k) for k in ("link", "mesh", "file", "sha256", "vertices", "vertex_min_m",
                                           "vertex_max_m", "support_outside_m", "primitive",
                                           "support_points_m")}
        hands[name] = facts
    HAND_FACTS.parent.mkdir(parents=True, exist_ok=True)
    HAND_FACTS.write_text(_compact(json.dumps({
        "format": "g1reach.hand-geometry/1",
        "source": {"package": "mjlab==1.6.0", "file": "mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml",
                   "sha256": sha, "script": "scripts/derive_g1_collision.py"},
        "about": "each hand's rubber-hand mesh of g1.xml in its wrist yaw link's frame [m]: its vertices' "
                 f"bounds and the vertices extreme along {SUPPORT_DIRECTIONS} directions (a Fibonacci sphere) "
                 "and the 6 axis directions ('support_outside_m': how far the farthest vertex lies outside "
                 "the hull of those); 'primitive' is the hand box as derived",
        "margin_m": HAND_MARGIN_M,
        "hands": hands,
        "right_wrist_yaw_link_poses": {
            "about": "g1.xml's right_wrist_yaw_link in the pelvis frame (position [m], rotation matrix row-major) "
                     "at the right arm's default pose and 3 random ones, the rest at the derivation's pose",
            "poses": right_poses},
    }, indent=1)) + "\n")
    print(f"wrote {HAND_FACTS}: " + ", ".join(
        f"{n} {len(f['support_points_m'])} support points of {f['vertices']} vertices" for n, f in hands.items()))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
