"""Room for a foreign plant, given in time where the path has none to give in space.

Admission's last min_energy variant (``nominal``, :data:`policy_runtime.admission.PLAN_VARIANTS`)
keeps only the runtime guard's own approach rule (d - v L >= the guard's margin,
``safety.proximity``): it is what lets a reach pass close around the body, and what a plant
that tracks late trips on. Measured (issue 10's combined randomised plant with the body, 240
episodes of seed 2026 through admission, 208 admitted, 2026-12-21): 4 reaches ran the
``nominal`` variant, and in each of the ``combined`` and ``payload`` conditions one of them
stopped for ``collision_imminent`` with no contact (the hand 30 mm from the head, closing at
0.25 m/s where the plan closes at 0.22 m/s). Slowing a plan along its own path by a factor
s divides every closing speed by s and keeps every distance, so the default variant's rule
with room (d - k L v / s >= the guard's margin + allowance, k and the allowance of
:class:`policy_runtime.energy_plan.planner.PlanOptions`; its extra clearance is for the path
between the plan's nodes, and the rollout is checked at 100 Hz) holds on its rollout wherever
the path itself is far enough from the body; :func:`with_room` picks the smallest such s
within the duration cap. Joint speeds drop by s, inertial torques by s^2; the torque limits
are checked again on the slowed plan.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from policy_runtime.energy_plan.problem import Boundary, MinEnergyProblem
from policy_runtime.energy_plan.spline import FIXED_PER_END, SplineTrajectory

#: A plan is slowed only from (nearly) rest: every joint of its start speed below this [rad/s]
#: (slowed by s, the plan starts at dq0 / s and the controller blends the difference out; from
#: a preempt that would leave the path. Chosen: 0.2 rad/s, 4 sigma of the 0.05 rad/s white
#: speed noise of a held arm, the integral's arm-speed gate ``policy_runtime.settle``).
REST_SPEED_RAD_S = 0.2
#: The rollout's sample period [s] (the loop's 0.01 s, as admission's path check).
ROLLOUT_DT_S = 0.01
#: The factor is found again on the slowed plan's own samples until it changes by less than
#: this [-] (its 100 Hz closing speeds are taken over other stretches of the path) ...
ROOM_TOLERANCE = 1e-3
#: ... or this many times [-] (chosen: measured on episode 200 of the combined plant, 1.79 x
#: at the plan's samples, then 3.3 % more, 0.1 % more, none).
ROOM_ITERATIONS = 4


def room_factor(trajectory: SplineTrajectory, collision, bound_m: np.ndarray, lookahead_s: float,
                dt_s: float = ROLLOUT_DT_S) -> float:
    """The smallest s >= 1 for which d - L v / s >= bound at every sample of the trajectory's
    rollout and pair with d > bound (v: the pair's closing speed at the plan's own timing
    [m/s], L = ``lookahead_s`` [s]; ``bound_m`` per sample [m]); 1 where no pair closes in
    on its bound. Samples where a pair is already inside the bound are left out: time cannot
    move the path."""
    n = len(bound_m)
    t = np.arange(n) * dt_s
    D = np.array([collision.distances(q) for q in trajectory.position(np.minimum(t, trajectory.duration_s))])
    closing = np.zeros_like(D)
    closing[:-1] = (D[:-1] - D[1:]) / dt_s
    room = D - bound_m[:, None]
    binds = (closing > 0.0) & (room > 0.0)
    if not binds.any():
        return 1.0
    return max(1.0, float(np.max(lookahead_s * closing[binds] / room[binds])))


def with_room(planner, plan, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, clearances, room, max_plan_s: float,
              dt_s: float = ROLLOUT_DT_S):
    """``plan`` (an :class:`~policy_runtime.energy_plan.planner.EnergyPlan` of ``planner``) slowed
    along its path until the approach rule of ``room`` (a ``PlanOptions``: its allowance and
    lookahead factor) holds against ``clearances`` on its rollout, or to
    the cap ``max_plan_s`` [s]; its energy [J] recomputed. The plan unchanged when it starts
    moving, needs no slowing, or slowed would break a torque limit."""
    traj = plan.trajectory
    if traj is None or clearances is None or np.max(np.abs(dq0_rad_s)) >= REST_SPEED_RAD_S:
        return plan
    T = traj.duration_s
    collision = clearances.collision
    full = clearances.guard_margin_m + room.approach_allowance_m  # at 100 Hz: no extra for between nodes
    L = clearances.guard_lookahead_s * room.approach_lookahead_factor
    start_m = float(np.min(collision.distances(q0_rad)))
    goal_m = float(np.min(collision.distances(traj.q_goal_rad)))
    s_max, s = max_plan_s / T, 1.0
    for _ in range(ROOM_ITERATIONS):  # the factor at the slowed plan's own 100 Hz samples
        slowed = SplineTrajectory(traj.ctrl_rad, s * T)
        n = int(math.floor(s * T / dt_s)) + 1
        bound = MinEnergyProblem.eased_bound(full, start_m, goal_m, np.arange(n) * dt_s / (s * T))
        more = room_factor(slowed, collision, bound, L, dt_s)
        if more <= 1.0 + ROOM_TOLERANCE or s >= s_max:
            break
        s = min(s * more, s_max)
    if s <= 1.0:
        return plan
    o = planner.options
    problem = MinEnergyProblem(planner.arm, planner.power, planner.basis,
                               Boundary(np.asarray(q0_rad, float), np.zeros_like(q0_rad), traj.q_goal_rad),
                               o.abs_smoothing_rad_s)
    ev = problem.evaluate(problem.pack(traj.ctrl_rad[FIXED_PER_END:-FIXED_PER_END], s * T))
    if np.any(np.abs(ev.tau) > planner.arm.torque_limit_nm * (1.0 - o.limit_margin)):
        return plan
    return dataclasses.replace(plan, trajectory=SplineTrajectory(traj.ctrl_rad.copy(), s * T), energy_j=ev.energy_j,
                               duration_s=s * T, stretch=s)
