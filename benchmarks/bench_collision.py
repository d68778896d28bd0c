"""Collision checks (issue 12), side by side in one run on this machine:

* the runtime proximity guard's check (``safety.proximity``: two Pinocchio/coal
  ``computeDistances`` over every pair, measured and one tick ahead) per tick [us], with
  the body only and with an 8-obstacle scene;
* the same distances with MuJoCo's ``mj_geomDistance`` on the plant model (one call per
  pair from Python), the alternative the issue names;
* the 100 Hz loop's tick compute on MuJoCo with and without the guard (real-time clock,
  1000 ticks of the same reach, 10 s each), so the guard's share of the tick shows.
"""

from __future__ import annotations

import time

import numpy as np


def _clear_configs(arm, cm, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        if cm.clearance(q).distance_m > 0.0:
            out.append(q)
    return np.array(out)


def _per_call_us(fn, qs: np.ndarray, repeat: int = 3) -> dict:
    best = []
    for _ in range(repeat):
        t = []
        for q in qs:
            t0 = time.perf_counter()
            fn(q)
            t.append(time.perf_counter() - t0)
        best.append(np.array(t))
    t = np.min(np.stack(best), axis=0) * 1e6
    return {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99))}


def _loop_compute(proximity: bool, ticks: int = 1000) -> dict:
    from arm import load_arm_model
    from arm.ik import solve_ik
    from policy_runtime.actor import load_actor
    from policy_runtime.controllers import PolicyController, ReachTarget
    from policy_runtime.energy import build_power_model
    from policy_runtime.driver import run_reach
    from policy_runtime.loop import ControlLoop, LoopConfig, RealTimeClock
    from safety.pipeline import FaultLatch, SafetyPipeline
    from sim_backend.mujoco_backend import MujocoBackend

    arm = load_arm_model()
    be = MujocoBackend()
    q0 = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
    be.reset(q0)
    p, R = arm.fk(q0 + np.array([-0.3, 0.2, 0.1, 0.3, 0.1, 0.1, 0.0]))
    sol = solve_ik(arm, p, R, q_init_rad=q0)
    cfg = LoopConfig(max_ticks=ticks, success_position_m=0.0, success_orientation_rad=0.0)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm, proximity=proximity), FaultLatch(),
                       build_power_model(arm), cfg, RealTimeClock())
    out = run_reach(loop, PolicyController(load_actor(arm=arm)), ReachTarget(p, R, sol.q_rad))
    return {"ticks": out.ticks, "reason": out.reason, "compute_ms": {k: v * 1e3 for k, v in out.compute_s.items()}}


def run() -> dict:
    import mujoco

    from arm import load_arm_model
    from arm.collision import Box, CollisionModel, Sphere
    from safety.proximity import ProximityGuard
    from sim_backend.mujoco_backend import MujocoBackend
    from sim_backend.mujoco_plant import COLLISION_PREFIX

    arm = load_arm_model()
    cm = CollisionModel(arm)
    qs = _clear_configs(arm, cm, 500)
    dq = np.full(7, 0.5)
    scene = [Sphere(f"apple{i}", (0.3 + 0.03 * i, 0.3, 0.3), 0.04) for i in range(4)] + \
            [Box(f"branch{i}", (0.45, 0.1 + 0.1 * i, 0.35), (0.2, 0.01, 0.01)) for i in range(4)]
    guard = ProximityGuard(cm.copy())
    guard_scene = ProximityGuard(cm.with_obstacles(scene))
    r = {"pairs_body": len(cm.pair_names), "pairs_scene8": len(guard_scene.model.pair_names)}
    r["guard_check_us_body"] = _per_call_us(lambda q: guard.check(q, dq), qs)
    r["guard_check_us_scene8"] = _per_call_us(lambda q: guard_scene.check(q, dq), qs)
    r["pinocchio_coal_distances_us_body"] = _per_call_us(cm.distances, qs)

    # MuJoCo's geom distance on the plant model, the same pairs, one call per pair
    be = MujocoBackend()
    m, d = be.model, be.data
    gid = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)[len(COLLISION_PREFIX):]: g for g in range(m.ngeom)
           if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith(COLLISION_PREFIX)}
    pairs = [(gid[a], gid[b]) for a, b in cm.pair_names if a in gid and b in gid]
    qadr = be._qadr
    fromto = np.zeros(6)

    def mj_distances(q):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        return [mujoco.mj_geomDistance(m, d, a, b, 1.0, fromto) for a, b in pairs]
    r["mujoco_geom_distance_us_body"] = _per_call_us(mj_distances, qs)
    # the two agree (MuJoCo's is capped at distmax = 1 m)
    diffs = [np.max(np.abs(np.minimum(cm.distances(q), 1.0) - np.array(mj_distances(q)))) for q in qs[:50]]
    r["mujoco_vs_coal_max_abs_diff_m"] = float(np.max(diffs))

    r["loop_with_guard"] = _loop_compute(True)
    r["loop_without_guard"] = _loop_compute(False)
    return r


def main() -> None:
    r = run()
    g, gs, pc, mj = (r["guard_check_us_body"], r["guard_check_us_scene8"], r["pinocchio_coal_distances_us_body"],
                     r["mujoco_geom_distance_us_body"])
    print(f"proximity_guard_check_us[body, {r['pairs_body']} pairs, 2 distance passes] p50 = {g['p50']:.1f}  "
          f"p99 = {g['p99']:.1f}")
    print(f"proximity_guard_check_us[body + 8 obstacles, {r['pairs_scene8']} pairs] p50 = {gs['p50']:.1f}  "
          f"p99 = {gs['p99']:.1f}")
    print(f"distances_us[pinocchio+coal computeDistances, {r['pairs_body']} pairs] p50 = {pc['p50']:.1f}  "
          f"p99 = {pc['p99']:.1f}")
    print(f"distances_us[mujoco mj_geomDistance per pair, {r['pairs_body']} pairs] p50 = {mj['p50']:.1f}  "
          f"p99 = {mj['p99']:.1f}  (max |difference| {r['mujoco_vs_coal_max_abs_diff_m'] * 1e3:.3f} mm)")
    for k in ("loop_with_guard", "loop_without_guard"):
        c = r[k]["compute_ms"]
        print(f"loop_tick_compute_ms[mujoco, policy, {k.replace('loop_', '')}, {r[k]['ticks']} ticks] "
              f"p50 = {c['p50']:.3f}  p99 = {c['p99']:.3f}")


if __name__ == "__main__":
    main()
