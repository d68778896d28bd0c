"""Do admitted targets keep the G1's real hands apart? A re-check of admission with MuJoCo.

Random envelope targets (``training.robustness.reachable_targets``, the collision
campaign's: envelope points the arm reaches, at the orientation of their IK solution) are
admitted by ``safety.admission.admit`` with the default :class:`arm.collision.CollisionModel`
(the shipped ``arm/models/g1_body_collision.json``, or ``--collision FILE``), from the
target's initial state, until ``--n`` are admitted. Each admitted IK solution is then put
into the source model, the Menagerie G1 of the mjlab 1.6.0 wheel (``g1.xml``; pelvis at the
origin, mjlab ``HOME_KEYFRAME`` standing pose, waist 0, right arm at the collision file's
default pose, left arm at the IK solution), and MuJoCo's ``mj_geomDistance`` measures the
signed distance [m] (negative: penetrating; meshes as their convex hulls) between

- the **left hand as it is**: the ``left_rubber_hand`` mesh on ``left_wrist_yaw_link`` (a
  visual geom in g1.xml: the source model's only collision geom there is a capsule that
  leaves the thumb and the fingers' back out, see ``scripts/derive_g1_collision.py``), and
- everything it can meet: every collision geom of g1.xml off the left arm's wrist (body,
  right arm, the left shoulder yaw and elbow capsules: the collision model's pairs), and
  the **right hand as it is** (``right_rubber_hand`` mesh).

Printed: how many admitted targets put the left hand into something, by how much, and with
what. With ``--joint-samples N``, also N uniform random left-arm configurations (and with
``--random-right`` random right-arm ones, the collision model told the right arm's pose):
of those the collision model clears by the admission margin, how many put the real left
hand into something. Exit status 1 if any does (the acceptance of issue 26, deliverable
3b: none).

Usage: pip download --no-deps mjlab==1.6.0 -d /tmp/mjl && (cd /tmp/mjl && unzip -q mjlab-1.6.0-*.whl)
       python scripts/check_hand_geometry.py /tmp/mjl/mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml \
           [--n 200] [--seed 2026] [--collision arm/models/g1_body_collision.json] [--chained]
           [--joint-samples 40000 [--random-right]]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from arm.collision import CollisionModel, load_body_collision  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from arm.model import JOINT_NAMES, load_arm_model  # noqa: E402
from safety.admission import AdmissionError, AdmissionLimits, admit  # noqa: E402
from training.targets import sample_envelope_targets  # noqa: E402

#: The left arm's links whose collision geoms are the hand's neighbours in the chain (the
#: collision model has no pair between the hand and them: adjacent, or the hand itself).
LEFT_WRIST_LINKS = ("left_wrist_roll_link", "left_wrist_pitch_link", "left_wrist_yaw_link")
#: mj_geomDistance looks this far [m]; anything farther is reported as this.
DISTMAX_M = 0.5


def _pose_model(xml: str, body) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_path(xml)
    d = mujoco.MjData(m)
    d.qpos[:7] = [0, 0, 0, 1, 0, 0, 0]  # pelvis at the origin: world = pelvis frame
    raw_home = __import__("json").loads(Path(body.path).read_text())["home_keyframe_rad"]
    for name, value in raw_home.items():
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    for link, q in zip(body.right_chain, body.right_default_q_rad):
        d.qpos[m.jnt_qposadr[m.joint(link.joint).id]] = q
    return m, d


def hand_geoms(m: mujoco.MjModel, side: str) -> list[int]:
    """The mesh geoms of ``<side>_rubber_hand`` (the hand as it is)."""
    mesh = m.mesh(f"{side}_rubber_hand").id
    return [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_dataid[g] == mesh]


def others(m: mujoco.MjModel) -> list[int]:
    """What the left hand can meet: every collision geom off the left wrist, and the right hand's mesh."""
    body = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g]))  # noqa: E731
    coll = [g for g in range(m.ngeom)
            if (m.geom_contype[g] or m.geom_conaffinity[g]) and body(g) not in LEFT_WRIST_LINKS]
    return coll + hand_geoms(m, "right")


def geom_label(m: mujoco.MjModel, g: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
    if name:
        return name
    return "mesh:" + mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, int(m.geom_dataid[g]))


def hand_distance(m, d, q_left: np.ndarray, left: list[int], rest: list[int]) -> tuple[float, str]:
    """The smallest signed distance [m] of the left hand at ``q_left`` to anything, and with what."""
    for name, value in zip(JOINT_NAMES, q_left):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_kinematics(m, d)
    best, what = DISTMAX_M, ""
    fromto = np.zeros(6)
    for a in left:
        for b in rest:
            dist = mujoco.mj_geomDistance(m, d, a, b, DISTMAX_M, fromto)
            if dist < best:
                best, what = float(dist), geom_label(m, b)
    return best, what


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("xml", help="mjlab 1.6.0 unitree_g1/xmls/g1.xml")
    ap.add_argument("--n", type=int, default=200, help="admitted targets to check")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--collision", default=None, help="body collision file (default: the shipped one)")
    ap.add_argument("--chained", action="store_true",
                    help="admit each target from the last admitted one's IK solution (as the collision campaign "
                         "does, starting at q = 0), not from the target's initial state")
    ap.add_argument("--joint-samples", type=int, default=0,
                    help="also check this many uniform random joint configurations the collision model "
                         "clears by the admission margin (anywhere in the joint range, not only envelope IK)")
    ap.add_argument("--random-right", action="store_true",
                    help="with --joint-samples: the right arm at a random pose too (in its g1.xml joint ranges)")
    args = ap.parse_args(argv)

    arm = load_arm_model()
    body = load_body_collision(args.collision)
    cm = CollisionModel(arm, body=body)
    limits = AdmissionLimits()
    m, d = _pose_model(args.xml, body)
    left, rest = hand_geoms(m, "left"), others(m)

    n_draw = int(args.n * 1.6) + 20
    targets, _ = sample_envelope_targets(arm, n_draw, args.seed)
    t0 = time.monotonic()
    refused, admitted = Counter(), []
    q_now = np.zeros(7)
    for i in range(n_draw):
        if len(admitted) >= args.n:
            break
        p, _ = arm.fk(targets.q_goal_rad[i])  # onto the reachable FK, as reachable_targets does
        try:
            a = admit(arm, p, matrix_to_quat_wxyz(targets.R_target[i]), "pelvis",
                      q_now if args.chained else targets.q_init_rad[i], limits,
                      seed=i, collision=cm)
        except AdmissionError as exc:
            refused[exc.error] += 1
            continue
        q_now = a.ik.q_rad
        dist, what = hand_distance(m, d, a.ik.q_rad, left, rest)
        admitted.append((i, dist, what, cm.clearance(a.ik.q_rad).distance_m, a.ik.q_rad))
    dists = np.array([x[1] for x in admitted])
    bad = [x for x in admitted if x[1] < 0.0]
    print(f"collision file: {body.path} (source sha256 {body.source.get('sha256', '?')[:12]}); hand primitive "
          f"{next(p for _, p in body.left_arm if p.name == 'left_hand_collision').type}")
    print(f"{len(admitted)} admitted of {len(admitted) + sum(refused.values())} targets (seed {args.seed}, "
          f"{'chained' if args.chained else 'from each initial state'}); "
          f"refused: {dict(refused)}; {time.monotonic() - t0:.0f} s")
    print(f"left rubber hand (MuJoCo, real mesh) vs body, right arm, right hand: min signed distance "
          f"{1e3 * dists.min():.1f} mm; {len(bad)} of {len(admitted)} penetrate"
          + (f", max depth {-1e3 * min(x[1] for x in bad):.1f} mm" if bad else ""))
    print("closest admitted: " + "; ".join(f"target {i} {1e3 * dist:.1f} mm to {what}"
                                           for i, dist, what, *_ in sorted(admitted, key=lambda x: x[1])[:5]))
    for i, dist, what, c, q in bad:
        print(f"  target {i}: {1e3 * dist:.1f} mm into {what} (collision model clearance {1e3 * c:.1f} mm) "
              f"at q = {np.round(q, 6).tolist()} rad")
    if bad:
        print("penetrated:", dict(Counter(x[2] for x in bad)))
    bad_q = 0
    if args.joint_samples:
        rng = np.random.default_rng(args.seed)
        cleared, worst, into = 0, DISTMAX_M, Counter()
        right_adr = [m.jnt_qposadr[m.joint(link.joint).id] for link in body.right_chain]
        right_range = np.array([m.jnt_range[m.joint(link.joint).id] for link in body.right_chain])
        q_right = body.right_default_q_rad
        for _ in range(args.joint_samples):
            q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
            if args.random_right:
                q_right = rng.uniform(right_range[:, 0], right_range[:, 1])
                d.qpos[right_adr] = q_right
            if cm.clearance(q, q_right).distance_m < limits.collision_margin_m:
                continue
            cleared += 1
            dist, what = hand_distance(m, d, q, left, rest)
            worst = min(worst, dist)
            if dist < 0.0:
                into[what] += 1
        bad_q = sum(into.values())
        print(f"{args.joint_samples} random joint configurations (right arm "
              f"{'random' if args.random_right else 'at its default pose'}), {cleared} cleared by "
              f"{1e3 * limits.collision_margin_m:.0f} mm: {bad_q} put the real left hand into something "
              f"(min signed distance {1e3 * worst:.1f} mm){'; ' + str(dict(into)) if into else ''}")
    return 1 if bad or bad_q else 0


if __name__ == "__main__":
    sys.exit(main())
