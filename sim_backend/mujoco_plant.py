"""The MuJoCo plant's model: the MJCF compiled with a ``PlantSpec``'s payload, masses and
passive joint terms, and with the G1's collision geoms (``arm.collision``) so that a
contact in the plant is physical and counted."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from arm.model import N_JOINTS
from sim_backend.mujoco_model import MujocoModelError
from sim_backend.plant import PlantSpec

#: Name of the payload body the plant adds under the end-effector body [-].
PAYLOAD_BODY = "plant_payload"
#: The end-effector body of the embedded arm (its origin is the EE frame).
EE_BODY = "left_wrist_yaw_link"


#: Contact bits: left-arm collision geoms collide with the body's (and not with each other
#: except the explicit pairs of ``arm.collision.LEFT_SELF_PAIRS``).
ARM_CONTYPE, ARM_CONAFFINITY = 1, 2
BODY_CONTYPE, BODY_CONAFFINITY = 2, 1
#: Prefix of the collision geoms the backend adds (visual geoms keep their names).
COLLISION_PREFIX = "collision/"


def _add_geom(body, name: str, prim, contype: int, conaffinity: int, placement=None) -> None:
    """A primitive of ``arm.collision`` as a MuJoCo geom on ``body`` (its frame; or at
    ``placement``, a pin.SE3 in that frame, for one posed elsewhere)."""
    shape, local = prim.shape()
    M = local if placement is None else placement
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(M.rotation).ravel())
    kind = type(shape).__name__
    if kind == "Sphere":
        gtype, size = mujoco.mjtGeom.mjGEOM_SPHERE, [shape.radius, 0, 0]
    elif kind == "Capsule":
        gtype, size = mujoco.mjtGeom.mjGEOM_CAPSULE, [shape.radius, shape.halfLength, 0]
    else:
        gtype, size = mujoco.mjtGeom.mjGEOM_BOX, list(shape.halfSide)
    body.add_geom(name=COLLISION_PREFIX + name, type=gtype, size=size, pos=list(M.translation), quat=list(quat),
                  contype=contype, conaffinity=conaffinity, density=0.0, group=3, rgba=[0.2, 0.6, 0.2, 0.3])


def add_body_collision(spec, path: Path) -> None:
    """The G1's collision primitives (``arm.collision``): the body and the right arm (at
    its default pose) static on the pelvis, the left arm's on its links, the left arm's
    own pairs explicit. A contact in the plant is then physical and counted."""
    from arm import load_arm_model
    from arm.collision import LEFT_SELF_PAIRS, CollisionModel

    cm = CollisionModel(load_arm_model(path))
    pelvis = spec.body("pelvis")
    if pelvis is None:
        raise MujocoModelError(path, "no body 'pelvis' to carry the body collision geoms")
    for prim in cm.body.body:
        _add_geom(pelvis, prim.name, prim, BODY_CONTYPE, BODY_CONAFFINITY)
    placed = dict(cm.placements(np.zeros(N_JOINTS)))
    for _, prim in cm.body.right_arm:
        _add_geom(pelvis, prim.name, prim, BODY_CONTYPE, BODY_CONAFFINITY, placement=placed[prim.name])
    for link, prim in cm.body.left_arm:
        body = spec.body(link)
        if body is None:
            raise MujocoModelError(path, f"no body {link!r} for {prim.name}")
        _add_geom(body, prim.name, prim, ARM_CONTYPE, ARM_CONAFFINITY)
    for a, b in LEFT_SELF_PAIRS:
        spec.add_pair(geomname1=COLLISION_PREFIX + a, geomname2=COLLISION_PREFIX + b)


def plant_model(path: Path, plant: PlantSpec, body_collision: bool = False) -> mujoco.MjModel:
    """The MJCF at ``path`` compiled with ``plant``'s changes (MjSpec edits):
    every body's mass and inertia x ``link_mass_scale``, joint damping, friction loss and
    armature x their scales, and a payload body (solid sphere inertia) welded to the
    end-effector body at ``payload_com_m`` in the EE frame; with ``body_collision`` the
    G1's collision geoms (:func:`add_body_collision`)."""
    spec = mujoco.MjSpec.from_file(str(path))
    if body_collision:
        add_body_collision(spec, path)
    if plant.link_mass_scale != 1.0:
        for body in spec.bodies:
            if body.name != "world":
                body.mass = body.mass * plant.link_mass_scale
                body.inertia = np.asarray(body.inertia) * plant.link_mass_scale
    for joint in spec.joints:
        joint.damping = np.asarray(joint.damping) * plant.damping_scale
        joint.frictionloss = joint.frictionloss * plant.frictionloss_scale
        joint.armature = joint.armature * plant.armature_scale
    if plant.payload_kg > 0:
        ee = spec.body(EE_BODY)
        if ee is None:
            raise MujocoModelError(path, f"no body {EE_BODY!r} to carry the payload")
        inertia = 0.4 * plant.payload_kg * plant.payload_radius_m ** 2  # solid sphere [kg m^2]
        # the body's origin at the centre of mass: ``ipos`` given as zero, since MuJoCo 4's
        # ``add_body`` otherwise also puts the inertial frame at ``pos`` *within* the body, the
        # centre of mass at 2 x payload_com_m (found 2026-12-21 by the gravity regressor's test;
        # every foreign-plant result before then carried its payload that far out)
        ee.add_body(name=PAYLOAD_BODY, pos=list(plant.payload_com_m), ipos=[0.0, 0.0, 0.0],
                    mass=plant.payload_kg, inertia=[inertia] * 3)
    return spec.compile()
