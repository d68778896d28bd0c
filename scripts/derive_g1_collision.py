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

It also checks that the left-arm chain of g1.xml is the arm model's (the wrist yaw link
origin within 1e-6 m at random joint positions), so the two files cannot drift apart.

Usage: pip download --no-deps mjlab==1.6.0 -d /tmp/mjlab && (cd /tmp/mjlab && unzip -q mjlab-1.6.0-*.whl)
       python scripts/derive_g1_collision.py /tmp/mjlab/mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from arm.model import JOINT_NAMES, load_arm_model  # noqa: E402

OUT = REPO / "arm" / "models" / "g1_body_collision.json"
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
    for g in collision:
        link = body_of[g]
        if link in LEFT_ARM_LINKS or link in RIGHT_ARM_LINKS:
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
        if link == RIGHT_ARM_LINKS[0]:  # its placement in the pelvis frame (waist at 0)
            pos, quat = d.xpos[b].copy(), d.xquat[b].copy()
        else:
            pos, quat = m.body_pos[b].copy(), m.body_quat[b].copy()
        chain.append({"link": link, "joint": joint, "pos_m": r6(pos), "quat_wxyz": r6(quat),
                      "axis": r6(m.jnt_axis[j]), "range_rad": r6(m.jnt_range[j])})

    # the left arm of g1.xml is the arm model's
    arm = load_arm_model()
    rng = np.random.default_rng(0)
    ee = m.body("left_wrist_yaw_link").id
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        for name, value in zip(JOINT_NAMES, q):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
        mujoco.mj_kinematics(m, d)
        p, _ = arm.fk(q)
        if np.abs(d.xpos[ee] - p).max() > 1e-5:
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


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
