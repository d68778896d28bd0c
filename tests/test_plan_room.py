"""policy_runtime.energy_plan.room: the ``nominal`` variant's plan, which keeps only the guard's
own approach rule, is slowed along its path until the rule with a foreign plant's room holds."""

import dataclasses

import numpy as np
import pytest

from arm import load_arm_model
from arm.kinematics import matrix_to_quat_wxyz
from policy_runtime.admission import PLAN_VARIANTS, ReachAdmission
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner, PlanOptions
from policy_runtime.energy_plan.problem import MinEnergyProblem
from policy_runtime.energy_plan.room import ROLLOUT_DT_S, with_room
from policy_runtime.loop import LoopConfig
from safety.admission import AdmissionLimits
from tests.test_admission_variants import NoPlan

ARM = load_arm_model()
POWER = build_power_model(ARM)
#: Issue 10's combined randomised plant, episode 200 of seed 2026 (measured 2026-12-21): the
#: held start and the goal beside the head; the default variant finds no plan, the nominal
#: one closes on the head at 0.22 m/s from 34 mm, and the plant, tracking 2 ticks late,
#: tripped the guard (``collision_imminent``) before its room was given in time.
Q_START_RAD = np.array([0.0882, 0.7103, 0.3619, 0.1317, -0.0311, -0.4237, -0.206])
Q_GOAL_RAD = np.array([-1.051, -0.0643, -0.6014, -0.195, 0.0426, -0.5278, 0.2613])
MAX_DURATION_S = 3.6
NOMINAL = PlanOptions(approach_allowance_m=0.0, approach_lookahead_factor=1.0)


@pytest.fixture(scope="module")
def case():
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    clear = Clearances.of_admission(gate.collision, gate.limits)
    planner = MinEnergyPlanner(ARM, POWER, NOMINAL)
    plan = planner.plan(Q_START_RAD, np.zeros(7), Q_GOAL_RAD, MAX_DURATION_S, clear)
    assert plan.trajectory is not None, plan.failure
    return gate, clear, planner, plan


def _rollout_rule(traj, clear, room: PlanOptions):
    """Per 100 Hz sample: min over closing pairs with room of d - k L v - bound [m]."""
    col = clear.collision
    t = np.arange(int(np.floor(traj.duration_s / ROLLOUT_DT_S)) + 1) * ROLLOUT_DT_S
    D = np.array([col.distances(q) for q in traj.position(t)])
    v = np.zeros_like(D)
    v[:-1] = (D[:-1] - D[1:]) / ROLLOUT_DT_S
    bound = MinEnergyProblem.eased_bound(clear.guard_margin_m + room.approach_allowance_m,
                                         float(np.min(col.distances(Q_START_RAD))),
                                         float(np.min(col.distances(Q_GOAL_RAD))), t / traj.duration_s)
    pred = D - np.maximum(v, 0) * clear.guard_lookahead_s * room.approach_lookahead_factor - bound[:, None]
    return np.where((v > 0) & (D > bound[:, None]), pred, np.inf).min(axis=1)


def test_the_nominal_plan_has_no_room_and_slowed_it_has(case):
    _, clear, planner, plan = case
    room = PlanOptions()
    assert _rollout_rule(plan.trajectory, clear, room).min() < -0.005  # 5 mm and more inside the room
    slowed = with_room(planner, plan, Q_START_RAD, np.zeros(7), clear, room, MAX_DURATION_S - SETTLE_ALLOWANCE_S)
    assert slowed.stretch > 1.0 and slowed.duration_s == pytest.approx(plan.duration_s * slowed.stretch, rel=1e-12)
    # the same path (at the slowed times) ...
    u = np.linspace(0.0, 1.0, 50)
    np.testing.assert_allclose(slowed.trajectory.position(u * slowed.duration_s), plan.trajectory.position(u * plan.duration_s),
                               atol=1e-12)
    # ... with the room, to the rollout's difference quotient (1e-9 m of closing speed x L)
    assert _rollout_rule(slowed.trajectory, clear, room).min() > -1e-6
    assert slowed.energy_j > plan.energy_j  # slower here costs holding power: the room is not free
    assert slowed.report()["stretch"] == slowed.stretch


def test_a_plan_from_motion_or_with_room_already_is_kept(case):
    _, clear, planner, plan = case
    room = PlanOptions()
    moving = np.zeros(7)
    moving[0] = 0.5  # a preempt: slowing would change the start speed
    assert with_room(planner, plan, Q_START_RAD, moving, clear, room, 3.3) is plan
    no_room_asked = dataclasses.replace(room, approach_allowance_m=0.0, approach_lookahead_factor=1.0)
    kept = with_room(planner, plan, Q_START_RAD, np.zeros(7), clear, no_room_asked, 3.3)
    assert kept.stretch == pytest.approx(1.0, abs=0.02)  # the plan keeps its own rule (to 1 mm at its nodes)


def test_admission_slows_the_nominal_variant_and_reports_it(case):
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    gate.energy_planners.update({v: NoPlan() for v in PLAN_VARIANTS[:-1]})  # only the nominal variant plans
    p, R = ARM.fk(Q_GOAL_RAD)
    out = gate.job(p.tolist(), matrix_to_quat_wxyz(R).tolist(), "pelvis", Q_START_RAD.copy(), "min_energy",
                   LoopConfig(), [], ik_seed_rad=Q_GOAL_RAD.tolist())
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    assert me["variant"] == "nominal" and me["ran"] == "plan" and me["stretch"] > 1.0, me
    assert out[5]["duration_s"] == pytest.approx(me["duration_s"], rel=1e-12)
