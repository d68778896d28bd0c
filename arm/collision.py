"""The G1 seen from its left arm: one collision model for admission, the runtime guard and the plant.

Primitives (``arm/models/g1_body_collision.json``, derived from the Menagerie G1 by
``scripts/derive_g1_collision.py``, see its docstring for the provenance):

- the **body** at the standing pose, static in the pelvis frame (pelvis, torso, head, hips,
  thighs, shins, feet);
- the **right arm**, a 7-joint chain placed at its measured pose where the robot reports
  it (:meth:`CollisionModel.clearance` ``q_right_rad``), else at a default pose;
- the **left arm**'s own links (shoulder yaw, elbow and wrist capsules, and the hand: the
  smallest box holding the G1's rubber hand mesh, + 2 mm), with a configurable
  hand/gripper volume on the wrist yaw link in place of the bare hand;
- **obstacles** of the scene (the harvesting stack's branches, trunk, bin), in the pelvis
  frame.

Distances are coal's (through Pinocchio's ``computeDistances``): signed, negative when
two primitives overlap [m]. Pairs: every left-arm primitive against every body, right-arm
and obstacle primitive, plus the left arm's non-adjacent link pairs (shoulder yaw - wrist,
shoulder yaw - hand, elbow - hand; elbow - wrist pitch is excluded as in the source model,
their capsules overlap by construction). A pair that no joint configuration can bring
within :data:`CULL_DISTANCE_M` is dropped (the whole left arm stays inside a ball about the
shoulder pitch joint), so the reported clearance is exact whenever it is below that.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence, Union

import coal
import numpy as np
import pinocchio as pin

from arm.model import ArmModel

#: Pairs that can never come closer than this are not computed [m] (every margin used is below).
CULL_DISTANCE_M = 0.15
#: Left-arm link pairs that are not adjacent in the chain but can touch (elbow - wrist
#: pitch is excluded in the source model: their capsules overlap at every pose).
LEFT_SELF_PAIRS = (("left_shoulder_yaw_collision", "left_wrist_collision"),
                   ("left_shoulder_yaw_collision", "left_hand_collision"),
                   ("left_elbow_yaw_collision", "left_hand_collision"))
HAND_GEOM = "left_hand_collision"
COLLISION_FORMAT = "g1reach.body-collision/1"


class CollisionModelError(ValueError):
    """A malformed primitive or collision file. Attributes: field, value, why."""

    def __init__(self, field: str, value, why: str) -> None:
        self.field, self.value, self.why = field, value, why
        super().__init__(f"{field} = {value!r}: {why}")


# ----------------------------------------------------------------------- primitives
def _vec(name: str, field_: str, value, n: int = 3) -> tuple[float, ...]:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CollisionModelError(f"{name}.{field_}", value, f"need {n} numbers") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CollisionModelError(f"{name}.{field_}", value, f"need {n} finite numbers")
    return tuple(float(x) for x in v)


def _positive(name: str, field_: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise CollisionModelError(f"{name}.{field_}", value, "need a number") from exc
    if not (math.isfinite(v) and v > 0.0):
        raise CollisionModelError(f"{name}.{field_}", value, "need a finite number > 0")
    return v


@dataclass(frozen=True)
class Sphere:
    """A sphere: centre [m], radius [m]."""

    name: str
    center_m: tuple[float, float, float]
    radius_m: float
    type: str = field(default="sphere", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _vec(self.name, "center_m", self.center_m))
        object.__setattr__(self, "radius_m", _positive(self.name, "radius_m", self.radius_m))

    def shape(self):
        return coal.Sphere(self.radius_m), pin.SE3(np.eye(3), np.array(self.center_m))

    def to_dict(self) -> dict:
        return {"name": self.name, "type": "sphere", "center_m": list(self.center_m), "radius_m": self.radius_m}


@dataclass(frozen=True)
class Capsule:
    """A capsule: the segment ``from_m`` - ``to_m`` [m] swept by a ball of ``radius_m`` [m]."""

    name: str
    from_m: tuple[float, float, float]
    to_m: tuple[float, float, float]
    radius_m: float
    type: str = field(default="capsule", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "from_m", _vec(self.name, "from_m", self.from_m))
        object.__setattr__(self, "to_m", _vec(self.name, "to_m", self.to_m))
        object.__setattr__(self, "radius_m", _positive(self.name, "radius_m", self.radius_m))

    def shape(self):
        a, b = np.array(self.from_m), np.array(self.to_m)
        length = float(np.linalg.norm(b - a))
        if length < 1e-9:  # a ball
            return coal.Sphere(self.radius_m), pin.SE3(np.eye(3), a)
        z = (b - a) / length
        R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), z).toRotationMatrix()
        return coal.Capsule(self.radius_m, length), pin.SE3(R, 0.5 * (a + b))

    def to_dict(self) -> dict:
        return {"name": self.name, "type": "capsule", "from_m": list(self.from_m), "to_m": list(self.to_m),
                "radius_m": self.radius_m}


@dataclass(frozen=True)
class Box:
    """A box: centre [m], half extents along its axes [m], orientation (w, x, y, z) of
    its axes in the pelvis frame (in its link's frame for an arm primitive)."""

    name: str
    center_m: tuple[float, float, float]
    half_extents_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    type: str = field(default="box", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _vec(self.name, "center_m", self.center_m))
        h = _vec(self.name, "half_extents_m", self.half_extents_m)
        if min(h) <= 0.0:
            raise CollisionModelError(f"{self.name}.half_extents_m", list(h), "need three numbers > 0")
        object.__setattr__(self, "half_extents_m", h)
        q = _vec(self.name, "orientation_wxyz", self.orientation_wxyz, 4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 0.01:
            raise CollisionModelError(f"{self.name}.orientation_wxyz", list(q), "need a unit quaternion (w, x, y, z)")
        object.__setattr__(self, "orientation_wxyz", tuple(float(x) / norm for x in q))

    def shape(self):
        w, x, y, z = self.orientation_wxyz
        R = pin.Quaternion(w, x, y, z).toRotationMatrix()
        return coal.Box(*(2.0 * np.array(self.half_extents_m))), pin.SE3(R, np.array(self.center_m))

    def to_dict(self) -> dict:
        return {"name": self.name, "type": "box", "center_m": list(self.center_m),
                "half_extents_m": list(self.half_extents_m), "orientation_wxyz": list(self.orientation_wxyz)}


Primitive = Union[Sphere, Capsule, Box]
PRIMITIVE_TYPES = {"sphere": Sphere, "capsule": Capsule, "box": Box}


def primitive_from_dict(d: dict) -> Primitive:
    """A primitive from its JSON form (``type`` sphere, capsule or box); raises
    :class:`CollisionModelError` naming the bad field."""
    if not isinstance(d, dict):
        raise CollisionModelError("primitive", d, "need an object")
    name = d.get("name")
    if not isinstance(name, str) or not name:
        raise CollisionModelError("name", name, "need a non-empty string")
    kind = d.get("type")
    cls = PRIMITIVE_TYPES.get(kind)
    if cls is None:
        raise CollisionModelError(f"{name}.type", kind, f"need one of {sorted(PRIMITIVE_TYPES)}")
    keys = {"sphere": ("center_m", "radius_m"), "capsule": ("from_m", "to_m", "radius_m"),
            "box": ("center_m", "half_extents_m")}[kind]
    missing = [k for k in keys if k not in d]
    if missing:
        raise CollisionModelError(f"{name}.{missing[0]}", None, f"a {kind} needs {list(keys)}")
    kw = {k: d[k] for k in keys}
    if kind == "box" and d.get("orientation_wxyz") is not None:
        kw["orientation_wxyz"] = d["orientation_wxyz"]
    return cls(name=name, **kw)


# ----------------------------------------------------------------------- the body file
@dataclass(frozen=True)
class RightArmLink:
    link: str
    joint: str
    pos_m: np.ndarray
    quat_wxyz: np.ndarray
    axis: np.ndarray


@dataclass(frozen=True)
class BodyCollision:
    """The contents of the body collision file (see the module docstring).

    Attributes:
        body: static primitives in the pelvis frame.
        left_arm: (link name, primitive in the link frame) of the left arm.
        right_chain: the right arm's links, root first (the first placed in the pelvis frame).
        right_arm: (link name, primitive in the link frame) of the right arm.
        right_default_q_rad: the right arm's pose when none is measured [rad], (7,).
        source: provenance (package, file, sha256, pose).
    """

    body: tuple[Primitive, ...]
    left_arm: tuple[tuple[str, Primitive], ...]
    right_chain: tuple[RightArmLink, ...]
    right_arm: tuple[tuple[str, Primitive], ...]
    right_default_q_rad: np.ndarray
    source: dict
    path: Path


def body_collision_path() -> Path:
    return Path(str(resources.files("arm") / "models" / "g1_body_collision.json")).resolve()


def load_body_collision(path: str | Path | None = None) -> BodyCollision:
    path = Path(path) if path is not None else body_collision_path()
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CollisionModelError("file", str(path), f"cannot read: {exc}") from exc
    if raw.get("format") != COLLISION_FORMAT:
        raise CollisionModelError("format", raw.get("format"), f"need {COLLISION_FORMAT}")

    def linked(items):
        return tuple((it["link"], primitive_from_dict(it)) for it in items)

    chain = tuple(RightArmLink(c["link"], c["joint"], np.asarray(c["pos_m"], float), np.asarray(c["quat_wxyz"], float),
                               np.asarray(c["axis"], float)) for c in raw["right_arm"]["chain"])
    q_r = np.asarray(raw["right_arm"]["default_q_rad"], float)
    if len(chain) != 7 or q_r.shape != (7,):
        raise CollisionModelError("right_arm", len(chain), "need a 7-link chain and a 7-joint default pose")
    return BodyCollision(tuple(primitive_from_dict(b) for b in raw["body"]), linked(raw["left_arm"]), chain,
                         linked(raw["right_arm"]["geoms"]), q_r, raw.get("source", {}), path)


# ----------------------------------------------------------------------- results
@dataclass(frozen=True)
class Clearance:
    """The closest pair: signed distance [m] (negative: overlapping), the left-arm
    primitive, the other one, and whether the other is a scene obstacle."""

    distance_m: float
    pair: tuple[str, str]
    obstacle: bool

    @property
    def kind(self) -> str:
        """``obstacle`` (the scene) or ``self`` (the robot's own body, right arm, left arm)."""
        return "obstacle" if self.obstacle else "self"

    def to_dict(self) -> dict:
        return {"distance_m": self.distance_m, "pair": list(self.pair), "kind": self.kind}


CLEAR = Clearance(float("inf"), ("", ""), False)


# ----------------------------------------------------------------------- the model
class CollisionModel:
    """The left arm against the body, the right arm, itself and the scene.

    Not thread-safe (one Pinocchio/coal data set): use :meth:`copy` per thread. A new
    scene is a new model (:meth:`with_obstacles`, cheap: the kinematic model is shared).

    Args:
        arm: the left-arm model (its Pinocchio model is extended by the right arm).
        body: the body collision file (default: the embedded one).
        obstacles: scene primitives in the pelvis frame.
        hand: the hand/gripper volume on ``left_wrist_yaw_link`` (its frame) in place of the
            bare hand's box (the body file's ``left_hand_collision``); None keeps that box.
        cull_distance_m: pairs that can never come closer than this are skipped [m].
    """

    def __init__(self, arm: ArmModel, body: BodyCollision | None = None, obstacles: Sequence[Primitive] = (),
                 hand: Primitive | None = None, cull_distance_m: float = CULL_DISTANCE_M) -> None:
        self.arm = arm
        self.body = body if body is not None else load_body_collision()
        self.hand = hand
        self.cull_distance_m = float(cull_distance_m)
        self.obstacles = tuple(obstacles)
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise CollisionModelError("obstacles", names, "names must be unique")
        self._build_kinematics()
        self._build_geometry()

    # -------------------------------------------------------------- construction
    def _build_kinematics(self) -> None:
        model = pin.Model(self.arm.model)
        parent = 0
        self.right_joint_ids = []
        for link in self.body.right_chain:
            w, x, y, z = link.quat_wxyz
            placement = pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), link.pos_m)
            jid = model.addJoint(parent, pin.JointModelRevoluteUnaligned(link.axis), placement, link.joint)
            model.addJointFrame(jid)
            model.addBodyFrame(link.link, jid, pin.SE3.Identity(), -1)
            self.right_joint_ids.append(jid)
            parent = jid
        self.model = model
        self.data = model.createData()
        self._q = np.zeros(model.nq)
        self._q[7:] = self.body.right_default_q_rad

    def _link_joint(self, link: str) -> tuple[int, pin.SE3]:
        fid = self.model.getFrameId(link)
        if fid >= self.model.nframes:
            raise CollisionModelError("link", link, "not a link of the arm models")
        frame = self.model.frames[fid]
        return frame.parentJoint, frame.placement

    def _add(self, gm: pin.GeometryModel, name: str, joint: int, placement: pin.SE3, prim: Primitive) -> int:
        shape, local = prim.shape()
        obj = pin.GeometryObject(name, joint, placement * local, shape)
        return gm.addGeometryObject(obj)

    def _build_geometry(self) -> None:
        gm = pin.GeometryModel()
        left: list[tuple[int, str]] = []
        for link, prim in self.body.left_arm:
            if prim.name == HAND_GEOM and self.hand is not None:
                prim = self.hand if self.hand.name == HAND_GEOM else _renamed(self.hand, HAND_GEOM)
            joint, placement = self._link_joint(link)
            left.append((self._add(gm, prim.name, joint, placement, prim), prim.name))
        others: list[tuple[int, bool]] = []
        for prim in self.body.body:
            others.append((self._add(gm, prim.name, 0, pin.SE3.Identity(), prim), False))
        for link, prim in self.body.right_arm:
            joint, placement = self._link_joint(link)
            others.append((self._add(gm, prim.name, joint, placement, prim), False))
        for prim in self.obstacles:
            others.append((self._add(gm, prim.name, 0, pin.SE3.Identity(), prim), True))
        self.geometry = gm
        self._left_ids = [i for i, _ in left]
        self._obstacle_ids = {j for j, is_obstacle in others if is_obstacle}
        # the whole left arm stays within this ball about the shoulder pitch joint
        shoulder, reach = self._left_arm_ball(gm)
        ball = coal.Sphere(reach)
        ball_at = coal.Transform3s(np.eye(3), shoulder)
        pairs: list[tuple[int, int, bool]] = []
        q0 = self._q.copy()
        pin.forwardKinematics(self.model, self.data, q0)
        gd = pin.GeometryData(gm)
        pin.updateGeometryPlacements(self.model, self.data, gm, gd)
        for j, is_obstacle in others:
            obj = gm.geometryObjects[j]
            if obj.parentJoint == 0:  # static: cull by the ball
                req, res = coal.DistanceRequest(), coal.DistanceResult()
                d = coal.distance(ball, ball_at, obj.geometry, coal.Transform3s(gd.oMg[j].rotation, gd.oMg[j].translation),
                                  req, res)
                if d > self.cull_distance_m:
                    continue
            for i in self._left_ids:
                pairs.append((i, j, is_obstacle))
        by_name = {name: i for i, name in left}
        for a, b in LEFT_SELF_PAIRS:
            pairs.append((by_name[a], by_name[b], False))
        for i, j, _ in pairs:
            gm.addCollisionPair(pin.CollisionPair(i, j))
        self._pair_geoms = np.array([(i, j) for i, j, _ in pairs], dtype=int).reshape(-1, 2)
        self._pair_obstacle = [o for _, _, o in pairs]
        self._pair_names = [(gm.geometryObjects[i].name, gm.geometryObjects[j].name) for i, j, _ in pairs]
        self.geometry_data = pin.GeometryData(gm)

    def _left_arm_ball(self, gm: pin.GeometryModel) -> tuple[np.ndarray, float]:
        """Centre (the shoulder pitch joint, fixed in the pelvis frame) and radius [m] of a
        ball that holds every left-arm primitive at every joint configuration."""
        model = self.model
        shoulder = np.array(model.jointPlacements[1].translation)  # joint 1's parent is the (fixed) universe
        reach_to_joint = {1: 0.0}
        for jid in range(2, 8):
            reach_to_joint[jid] = reach_to_joint[model.parents[jid]] + float(np.linalg.norm(
                model.jointPlacements[jid].translation))
        radius = 0.0
        for i in self._left_ids:
            obj = gm.geometryObjects[i]
            g = obj.geometry
            extent = (getattr(g, "radius", 0.0) + getattr(g, "halfLength", 0.0)) if not isinstance(g, coal.Box) \
                else float(np.linalg.norm(g.halfSide))
            radius = max(radius, reach_to_joint[obj.parentJoint] + float(np.linalg.norm(obj.placement.translation))
                         + extent)
        return shoulder, radius

    def motion_bounds(self) -> np.ndarray:
        """Per pair and left-arm joint, how far the pair's distance can change per radian of
        that joint [m/rad], (n_pairs, 7), for every configuration: the distance of the
        joint's origin to the farthest point of the pair's moving primitive (the sum of the
        joint offsets down the chain, the primitive's placement and its extent; both
        primitives of a self pair). A signed distance is 1-Lipschitz in the points' motion
        and a rotation by dq about an axis moves a point at most |dq| times its distance from
        the axis, so |d(q') - d(q)| <= sum_i bounds[k, i] |q'_i - q_i| (the proximity guard's
        broad phase, ``safety.proximity``)."""
        model, gm = self.model, self.geometry
        n_arm = len(self.arm.joint_names)
        # reach[i][j]: sum of the joint offsets from left-arm joint i (1-based) down to joint j
        reach = np.zeros((n_arm + 1, n_arm + 1))
        for i in range(1, n_arm + 1):
            for j in range(i + 1, n_arm + 1):
                reach[i, j] = reach[i, model.parents[j]] + float(np.linalg.norm(model.jointPlacements[j].translation))

        def bound(gid: int) -> np.ndarray:
            obj = gm.geometryObjects[gid]
            out = np.zeros(n_arm)
            if not 1 <= obj.parentJoint <= n_arm:
                return out  # static (body, right arm at its fixed pose, scene)
            g = obj.geometry
            extent = float(np.linalg.norm(g.halfSide)) if isinstance(g, coal.Box) else \
                getattr(g, "radius", 0.0) + getattr(g, "halfLength", 0.0)
            own = float(np.linalg.norm(obj.placement.translation)) + extent
            for i in range(1, obj.parentJoint + 1):
                out[i - 1] = reach[i, obj.parentJoint] + own
            return out

        per_geom = {gid: bound(gid) for gid in set(self._pair_geoms.ravel().tolist())}
        return np.array([per_geom[i] + per_geom[j] for i, j in self._pair_geoms]).reshape(-1, n_arm)

    def distances_of(self, q_left_rad: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """Signed distance [m] of the pairs with indices ``pairs`` (of :attr:`pair_names`) at
        ``q_left_rad`` [rad] (7,) (the right arm at its last pose): the same narrow phase as
        :meth:`distances` (Pinocchio's ``computeDistance``), for a few pairs."""
        q = self._set_q(q_left_rad, None)
        gm, gd = self.geometry, self.geometry_data
        pin.updateGeometryPlacements(self.model, self.data, gm, gd, q)
        out = np.empty(len(pairs))
        for n, k in enumerate(pairs):
            out[n] = pin.computeDistance(gm, gd, int(k)).min_distance
        return out

    # -------------------------------------------------------------- queries
    @property
    def pair_names(self) -> list[tuple[str, str]]:
        return list(self._pair_names)

    def with_obstacles(self, obstacles: Sequence[Primitive]) -> "CollisionModel":
        """The same robot with another scene."""
        return CollisionModel(self.arm, self.body, obstacles, self.hand, self.cull_distance_m)

    def copy(self) -> "CollisionModel":
        return self.with_obstacles(self.obstacles)

    def configuration(self, q_left_rad: np.ndarray, q_right_rad: np.ndarray | None = None) -> np.ndarray:
        """The model's full configuration [rad] (14,) with the left arm at ``q_left_rad`` and the
        right arm at ``q_right_rad`` (None: its last given pose); the model's own buffer, valid
        until the next query (e.g. for Pinocchio's Jacobians of the witness points)."""
        return self._set_q(q_left_rad, q_right_rad)

    def _set_q(self, q_left_rad: np.ndarray, q_right_rad: np.ndarray | None) -> np.ndarray:
        q = self._q
        q[:7] = q_left_rad
        if q_right_rad is not None:
            q[7:] = q_right_rad
        return q

    def clearance(self, q_left_rad: np.ndarray, q_right_rad: np.ndarray | None = None) -> Clearance:
        """The closest pair at the left arm's ``q_left_rad`` [rad] (7,) and the right arm's
        ``q_right_rad`` [rad] (7,) (None: its last given pose, initially the default)."""
        if not self._pair_names:
            return CLEAR
        q = self._set_q(q_left_rad, q_right_rad)
        k = pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return Clearance(float(self.geometry_data.distanceResults[k].min_distance), self._pair_names[k],
                         self._pair_obstacle[k])

    def clearance_of(self, k: int, distance_m: float) -> Clearance:
        """Pair ``k`` (of :attr:`pair_names`) at ``distance_m`` [m] as a :class:`Clearance`."""
        return Clearance(distance_m, self._pair_names[k], self._pair_obstacle[k])

    def point_clearance(self, p_m: np.ndarray) -> Clearance:
        """Signed distance of a point [m] (pelvis frame) to the body, the right arm (at its
        last pose) and the scene: negative inside one; the pair is (``"target"``, it)."""
        pin.forwardKinematics(self.model, self.data, self._q)
        gd = pin.GeometryData(self.geometry)
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, gd)
        point, at = coal.Sphere(1e-6), coal.Transform3s(np.eye(3), np.asarray(p_m, float))
        best = CLEAR
        left = set(self._left_ids)
        for j, obj in enumerate(self.geometry.geometryObjects):
            if j in left:
                continue
            d = coal.distance(point, at, obj.geometry, coal.Transform3s(gd.oMg[j].rotation, gd.oMg[j].translation),
                              coal.DistanceRequest(), coal.DistanceResult())
            if d < best.distance_m:
                best = Clearance(float(d), ("target", obj.name), j in self._obstacle_ids)
        return best

    def distances(self, q_left_rad: np.ndarray, q_right_rad: np.ndarray | None = None) -> np.ndarray:
        """Signed distance of every pair [m], in the order of :attr:`pair_names`."""
        if not self._pair_names:
            return np.zeros(0)
        q = self._set_q(q_left_rad, q_right_rad)
        pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return np.fromiter((r.min_distance for r in self.geometry_data.distanceResults), float,
                           len(self._pair_names))

    def placements(self, q_left_rad: np.ndarray, q_right_rad: np.ndarray | None = None) -> list[tuple[str, pin.SE3]]:
        """(name, pelvis-frame placement) of every primitive, for drawing."""
        q = self._set_q(q_left_rad, q_right_rad)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, self.geometry_data)
        return [(o.name, pin.SE3(self.geometry_data.oMg[i])) for i, o in enumerate(self.geometry.geometryObjects)]


def _renamed(prim: Primitive, name: str) -> Primitive:
    d = prim.to_dict()
    d["name"] = name
    return primitive_from_dict(d)
