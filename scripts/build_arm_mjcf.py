"""Write ``arm/models/g1_left_arm.xml`` from ``shared/reference/g1_left_arm_chain.json``.

Run once by a developer when the reference chain changes; the XML it writes is the
committed source of truth that both Pinocchio and MuJoCo load.

Sources:
- body poses, masses, inertias, joint axes: ``g1_left_arm_chain.json`` (MuJoCo Menagerie
  ``unitree_g1/g1.xml``, G1 29-DOF rev 1.0);
- joint limits: the paper's ``tab:joint_limits`` (rounded to 1 mrad there);
- torque limits: the reference README (MJCF ``actuatorfrcrange``);
- armature: rotor inertia reflected through the gearbox, as in Menagerie's G1 model
  (5020 motor 0.003609725 kg m^2 on shoulder/elbow/wrist roll, 4010 motor 0.00425 kg m^2
  on wrist pitch/yaw);
- damping 0.05 N m s/rad and friction loss 0.1 N m per joint: plausible values for the
  G1 arm joints (small-gear planetary actuators); not identified, documented here.

Usage: python scripts/build_arm_mjcf.py ../shared/reference/g1_left_arm_chain.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# tab:joint_limits of the paper [rad]
PAPER_LIMITS_RAD = {
    "left_shoulder_pitch_joint": (-3.089, 2.670),
    "left_shoulder_roll_joint": (-1.588, 2.252),
    "left_shoulder_yaw_joint": (-2.618, 2.618),
    "left_elbow_joint": (-1.047, 2.094),
    "left_wrist_roll_joint": (-1.972, 1.972),
    "left_wrist_pitch_joint": (-1.614, 1.614),
    "left_wrist_yaw_joint": (-1.614, 1.614),
}
TORQUE_LIMIT_NM = {
    "left_shoulder_pitch_joint": 25.0,
    "left_shoulder_roll_joint": 25.0,
    "left_shoulder_yaw_joint": 25.0,
    "left_elbow_joint": 25.0,
    "left_wrist_roll_joint": 25.0,
    "left_wrist_pitch_joint": 5.0,
    "left_wrist_yaw_joint": 5.0,
}
ARMATURE_KGM2 = {
    "left_shoulder_pitch_joint": 0.003609725,
    "left_shoulder_roll_joint": 0.003609725,
    "left_shoulder_yaw_joint": 0.003609725,
    "left_elbow_joint": 0.003609725,
    "left_wrist_roll_joint": 0.003609725,
    "left_wrist_pitch_joint": 0.00425,
    "left_wrist_yaw_joint": 0.00425,
}
DAMPING_NMS_PER_RAD = 0.05
FRICTIONLOSS_NM = 0.1


def fmt(values) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def main(chain_path: str, out_path: str) -> None:
    chain = json.loads(Path(chain_path).read_text())
    children: dict[str, list[dict]] = {}
    for body in chain:
        children.setdefault(body["parent"], []).append(body)

    lines: list[str] = []

    def emit(body: dict, depth: int) -> None:
        ind = "  " * depth
        name = body["body"]
        lines.append(f'{ind}<body name="{name}" pos="{fmt(body["pos"])}" quat="{fmt(body["quat_wxyz"])}">')
        lines.append(
            f'{ind}  <inertial pos="{fmt(body["com"])}" quat="{fmt(body["inertia_quat_wxyz"])}" '
            f'mass="{body["mass"]:.9g}" diaginertia="{fmt(body["diag_inertia"])}"/>'
        )
        joint = body["joint"]
        if joint in PAPER_LIMITS_RAD:  # arm joint; waist joints are held at 0 (no joint)
            lo, hi = PAPER_LIMITS_RAD[joint]
            lines.append(
                f'{ind}  <joint name="{joint}" axis="{fmt(body["axis"])}" range="{lo} {hi}" '
                f'armature="{ARMATURE_KGM2[joint]}" actuatorfrcrange="{-TORQUE_LIMIT_NM[joint]} {TORQUE_LIMIT_NM[joint]}"/>'
            )
        kids = children.get(name, [])
        if kids:
            # a capsule from this body's origin to each child's origin (visual, no contact)
            for kid in kids:
                p = kid["pos"]
                if sum(abs(x) for x in p) > 1e-6:
                    lines.append(f'{ind}  <geom class="link" fromto="0 0 0 {fmt(p)}"/>')
        elif name == "left_wrist_yaw_link":
            lines.append(f'{ind}  <geom class="hand" fromto="0 0 0 0.1 0 0"/>')
            lines.append(f'{ind}  <site name="left_ee" pos="0 0 0" size="0.01"/>')
        for kid in kids:
            emit(kid, depth + 1)
        lines.append(f"{ind}</body>")

    body_xml: list[str] = []
    lines = body_xml
    lines.append('    <body name="pelvis" pos="0 0 0">')
    lines.append('      <geom class="link" type="sphere" size="0.06" rgba="0.3 0.3 0.35 1"/>')
    for kid in children["pelvis"]:
        emit(kid, 3)
    lines.append("    </body>")

    actuators = [
        f'    <motor name="{j.replace("_joint", "")}" joint="{j}" ctrlrange="{-t} {t}"/>'
        for j, t in TORQUE_LIMIT_NM.items()
    ]
    xml = f"""<!--
  Unitree G1 (29-DOF rev 1.0) left arm, torso fixed, written by scripts/build_arm_mjcf.py
  from shared/reference/g1_left_arm_chain.json. Do not edit by hand.
  Frame: pelvis = world; x forward, y left, z up. Waist joints held at 0 (no joint).
  Joint limits: paper tab:joint_limits [rad]. Torque limits [N m]: reference README.
  Armature [kg m^2]: Menagerie G1 rotor inertias. Damping {DAMPING_NMS_PER_RAD} N m s/rad and
  friction loss {FRICTIONLOSS_NM} N m: plausible, not identified (see the script's docstring).
  End-effector: origin of left_wrist_yaw_link (site left_ee).
  Geometry: capsules between joint origins, visual only (contype/conaffinity 0).
-->
<mujoco model="g1_left_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="{DAMPING_NMS_PER_RAD}" frictionloss="{FRICTIONLOSS_NM}"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="link">
      <geom type="capsule" size="0.02" rgba="0.7 0.7 0.75 1"/>
    </default>
    <default class="hand">
      <geom type="capsule" size="0.025" rgba="0.9 0.5 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
{chr(10).join(body_xml)}
  </worldbody>
  <actuator>
{chr(10).join(actuators)}
  </actuator>
</mujoco>
"""
    Path(out_path).write_text(xml)


if __name__ == "__main__":
    chain = sys.argv[1] if len(sys.argv) > 1 else "../shared/reference/g1_left_arm_chain.json"
    out = sys.argv[2] if len(sys.argv) > 2 else str(Path(__file__).resolve().parents[1] / "arm/models/g1_left_arm.xml")
    main(chain, out)
