"""The 100 Hz loop on MuJoCo: tick compute time, lateness over 1,000 real-time ticks; and, side
by side, the feed-forward's cost per tick without and with an active load estimate
(``policy_runtime.gravity_estimate``) and the default controller's loaded model per reach."""

from __future__ import annotations

import numpy as np


def run(max_ticks: int = 1000, realtime: bool = True, controller: str = "policy") -> dict:
    from arm import load_arm_model
    from arm.ik import solve_ik
    from policy_runtime.actor import load_actor
    from policy_runtime.controllers import MinJerkController, PolicyController, ReachTarget
    from policy_runtime.energy import build_power_model
    from policy_runtime.driver import run_reach
    from policy_runtime.loop import ControlLoop, LoopConfig, RealTimeClock, SimulatedClock
    from safety.pipeline import FaultLatch, SafetyPipeline
    from sim_backend.mujoco_backend import MujocoBackend

    arm = load_arm_model()
    be = MujocoBackend()
    q0 = arm.q_centre_rad
    be.reset(q0)
    p, R = arm.fk(q0 + np.array([0.5, 0.3, -0.3, 0.4, 0.2, 0.1, -0.1]))
    sol = solve_ik(arm, p, R, q_init_rad=q0)
    # tolerance 0: the trial runs all max_ticks ticks (holding at the target once there)
    cfg = LoopConfig(max_ticks=max_ticks, success_position_m=0.0, success_orientation_rad=0.0, gravity_feedforward=True)
    loop = ControlLoop(be, arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm), cfg,
                       RealTimeClock() if realtime else SimulatedClock())
    ctrl = PolicyController(load_actor(arm=arm)) if controller == "policy" else MinJerkController(2.5, 0.01)
    out = run_reach(loop, ctrl, ReachTarget(p, R, sol.q_rad))
    return {"ticks": out.ticks, "compute_ms": {k: v * 1e3 for k, v in out.compute_s.items()},
            "lateness_ms": {k: v * 1e3 for k, v in out.lateness_s.items()}, "reason": out.reason}


def load_estimate_cost(calls: int = 5000) -> dict:
    """Per call [us]: ``ControlLoop.tau_ff`` with no estimate and with one fitted (0.3 kg, links
    1.1 x), and ``ArmModel.with_load`` (once per reach, the default controller's model)."""
    import timeit

    from arm import load_arm_model
    from policy_runtime.energy import build_power_model
    from policy_runtime.loop import ControlLoop, SimulatedClock
    from safety.pipeline import FaultLatch, SafetyPipeline
    from sim_backend.mujoco_backend import MujocoBackend

    arm = load_arm_model()
    loop = ControlLoop(MujocoBackend(), arm, SafetyPipeline.for_arm(arm), FaultLatch(), build_power_model(arm),
                       clock=SimulatedClock())
    q = arm.q_centre_rad
    theta = np.array([0.1, 0.3, 0.006, 0.0, 0.003])
    out = {"tau_ff_no_estimate_us": timeit.timeit(lambda: loop.tau_ff(q), number=calls) / calls * 1e6}
    loop.gravity_estimator.theta[:] = theta
    out["tau_ff_with_estimate_us"] = timeit.timeit(lambda: loop.tau_ff(q), number=calls) / calls * 1e6
    out["with_load_per_reach_us"] = timeit.timeit(lambda: arm.with_load(theta), number=calls // 10) / (calls // 10) * 1e6
    return out


def main() -> None:
    e = load_estimate_cost()
    print(f"tau_ff_us[no estimate] = {e['tau_ff_no_estimate_us']:.1f}  tau_ff_us[estimate fitted] = "
          f"{e['tau_ff_with_estimate_us']:.1f}  with_load_us[per reach] = {e['with_load_per_reach_us']:.1f}")
    r = run()
    c, l = r["compute_ms"], r["lateness_ms"]
    print(f"loop_tick_compute_ms[mujoco, policy, 100 Hz, {r['ticks']} ticks] p50 = {c['p50']:.3f}  p99 = {c['p99']:.3f}"
          f"  max = {c['max']:.3f}")
    print(f"loop_lateness_ms[mujoco, policy, 100 Hz, {r['ticks']} ticks] p50 = {l['p50']:.3f}  p99 = {l['p99']:.3f}"
          f"  max = {l['max']:.3f}")


if __name__ == "__main__":
    main()
