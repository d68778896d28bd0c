"""The min_energy reach's goal posture: the pose's self-motion walked (arm.self_motion), the
cheapest posture chosen (policy_runtime.energy_plan.goal_posture) and run by admission."""

import math

import numpy as np
import pytest

from arm import load_arm_model
from arm.collision import CollisionModel
from arm.kinematics import orientation_error, quat_wxyz_to_matrix
from arm.self_motion import SelfMotionInputError, SelfMotionOptions, self_motion_postures
from policy_runtime.admission import ReachAdmission
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S, SETTLE_ALLOWANCE_S
from policy_runtime.energy_plan.goal_posture import (GoalPostureOptions, GoalPostureOptionsError, choose_goal_posture,
                                                     holding_power_w)
from policy_runtime.energy_plan.planner import Clearances, EnergyPlan, MinEnergyPlanner
from policy_runtime.energy_plan.spline import SplineTrajectory
from policy_runtime.loop import LoopConfig
from safety.admission import AdmissionLimits

ARM = load_arm_model()
POWER = build_power_model(ARM)
OPT = SelfMotionOptions()
#: Service benchmark reach 57 (``results/energy_service/nominal_n200_v4.json``: envelope target
#: of seed 2026 from home, the start as measured after the move home) [rad], [m], [-]: the
#: lever's largest saving (``results/energy_service/goal_posture_lever_n60.json``: 10.8 -> 6.3 J).
START_Q_RAD = np.array([-0.21183, 0.39178, -0.09769, 0.52355, -0.10099, -0.00433, 0.05658])
TARGET_P_M = np.array([0.18616, 0.10425, 0.16178])
TARGET_WXYZ = np.array([0.87413, -0.31401, -0.36778, -0.04504])


def _pose(q):
    return ARM.fk(np.asarray(q, float))


def _ik_goal(admission: ReachAdmission) -> np.ndarray:
    out = admission.job(TARGET_P_M.tolist(), TARGET_WXYZ.tolist(), "pelvis", START_Q_RAD, "minjerk", LoopConfig(), [])
    assert out[0] == "ok", out
    return np.asarray(out[4], float)


@pytest.fixture(scope="module")
def ik_goal():
    return _ik_goal(ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01))


# -- the walk ----------------------------------------------------------------------------
def test_every_posture_of_the_walk_puts_the_hand_at_the_pose_within_the_projection_tolerance(ik_goal):
    p, R = _pose(ik_goal)
    walk = self_motion_postures(ARM, ik_goal, p, R, options=OPT)
    assert len(walk) > 10  # this pose has room on both sides
    s = [x[0] for x in walk]
    assert s == sorted(s) and 0.0 in s and min(s) < 0 < max(s)
    assert max(abs(v) for v in s) <= OPT.max_travel_rad + 1e-9
    for _, q in walk:
        pq, Rq = _pose(q)
        # the projection's own tolerances, the bar it stops at
        assert np.linalg.norm(pq - p) < OPT.project_tol_m
        assert np.linalg.norm(orientation_error(R, Rq)) < OPT.project_tol_rad
        assert ARM.within_limits(q)


def test_the_walk_moves_in_joint_space_by_about_its_step_and_not_the_hand(ik_goal):
    p, R = _pose(ik_goal)
    walk = self_motion_postures(ARM, ik_goal, p, R, options=OPT)
    for (_, qa), (_, qb) in zip(walk, walk[1:]):
        dq = qb - qa
        # the step plus the projection's correction (first order in the step: <= 2x, no jump
        # to another branch of the family)
        assert 0.5 * OPT.step_rad < np.linalg.norm(dq) < 2.0 * OPT.step_rad
        # along the null space: the hand's motion to first order is J dq ~ 0, i.e. far below
        # what the same joint step would move the hand in the worst direction
        J = ARM.jacobian(qa)
        assert np.linalg.norm(J @ dq) < 0.1 * np.linalg.svd(J, compute_uv=False)[0] * np.linalg.norm(dq)


def test_a_walk_whose_every_posture_is_refused_leaves_the_ik_posture_alone(ik_goal):
    p, R = _pose(ik_goal)
    walk = self_motion_postures(ARM, ik_goal, p, R, accept=lambda q: False, options=OPT)
    assert len(walk) == 1 and walk[0][0] == 0.0 and np.array_equal(walk[0][1], ik_goal)


def test_walk_options_out_of_range_say_which():
    with pytest.raises(SelfMotionInputError) as e:
        SelfMotionOptions(step_rad=0.0)
    assert e.value.field == "step_rad"
    with pytest.raises(GoalPostureOptionsError) as e:
        GoalPostureOptions(min_saving=1.0)
    assert e.value.field == "min_saving"


# -- the choice --------------------------------------------------------------------------
def test_holding_power_is_the_power_models_absolute_power_at_rest():
    q = ARM.q_centre_rad
    g = ARM.gravity_torque(q)
    # eq:power at dq = 0: only the copper term, b tau^2 (the baseline added back)
    assert holding_power_w(ARM, POWER, q) == pytest.approx(float(np.sum(POWER.params.b * g * g)), rel=1e-12)


def test_the_chosen_posture_is_cheaper_once_planned_and_held(ik_goal):
    """The behaviour bought: planned with the body's clearance and held for the settle
    allowance, the chosen posture costs less than the IK's (reach 57: planner energies)."""
    planner = MinEnergyPlanner(ARM, POWER)
    p, R = _pose(ik_goal)
    cm = CollisionModel(ARM)
    lim = AdmissionLimits()
    clear = Clearances.of_admission(cm, lim)
    goal = choose_goal_posture(planner, START_Q_RAD, np.zeros(7), ik_goal, p, R,
                               DEFAULT_MAX_DURATION_S - SETTLE_ALLOWANCE_S,
                               clearance=lambda q: cm.clearance(q).distance_m,
                               clearance_m=lim.collision_margin_m + 0.008)
    assert goal.moved and goal.why == "cheapest"
    assert goal.score_j < (1 - GoalPostureOptions().min_saving) * goal.ik_score_j
    plans = [planner.plan(START_Q_RAD, np.zeros(7), q, DEFAULT_MAX_DURATION_S, clear) for q in (ik_goal, goal.q_rad)]
    assert all(pl.trajectory is not None for pl in plans)
    held = [pl.energy_j + SETTLE_ALLOWANCE_S * holding_power_w(ARM, POWER, q)
            for pl, q in zip(plans, (ik_goal, goal.q_rad))]
    # measured 10.8 -> 6.5 J: a margin far wider than the planner's 1e-3 feasibility rounding
    assert held[1] < 0.8 * held[0], held


def test_no_posture_is_chosen_where_the_saving_is_below_the_margin(ik_goal):
    planner = MinEnergyPlanner(ARM, POWER)
    p, R = _pose(ik_goal)
    goal = choose_goal_posture(planner, START_Q_RAD, np.zeros(7), ik_goal, p, R, 3.3,
                               options=GoalPostureOptions(min_saving=0.9))
    assert not goal.moved and np.array_equal(goal.q_rad, ik_goal) and goal.why.startswith("ik:")
    assert goal.postures > 10 and goal.score_j == goal.ik_score_j


# -- through admission -------------------------------------------------------------------
def test_a_min_energy_reach_ends_in_the_chosen_posture_and_says_so(ik_goal):
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    out = gate.job(TARGET_P_M.tolist(), TARGET_WXYZ.tolist(), "pelvis", START_Q_RAD, "min_energy", LoopConfig(), [])
    assert out[0] == "ok", out
    report, q_goal, plan = out[1], np.asarray(out[4]), out[5]
    me = report["min_energy"]
    gp = me["goal_posture"]
    assert me["ran"] == "plan" and gp["why"] == "cheapest" and gp["self_motion_rad"] != 0.0
    assert np.allclose(gp["ik_q_rad"], report["ik_solution_rad"]) and np.allclose(gp["q_rad"], q_goal)
    assert not np.allclose(q_goal, ik_goal, atol=1e-3)
    traj = SplineTrajectory.from_dict(plan)
    assert np.allclose(traj.q_goal_rad, q_goal, atol=1e-9)  # the plan ends where the reach holds
    pq, Rq = _pose(q_goal)
    R_t = quat_wxyz_to_matrix(TARGET_WXYZ / np.linalg.norm(TARGET_WXYZ))
    assert np.linalg.norm(pq - TARGET_P_M) < report["ik_position_residual_m"] + OPT.project_tol_m
    assert np.linalg.norm(orientation_error(R_t, Rq)) < report["ik_orientation_residual_rad"] + OPT.project_tol_rad
    assert gp["hold_w"] < gp["ik_hold_w"] or gp["score_j"] < gp["ik_score_j"]


def test_with_the_choice_off_the_reach_ends_in_the_ik_posture(ik_goal):
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01, goal_posture=False)
    out = gate.job(TARGET_P_M.tolist(), TARGET_WXYZ.tolist(), "pelvis", START_Q_RAD, "min_energy", LoopConfig(), [])
    assert out[0] == "ok", out
    assert np.allclose(out[4], ik_goal) and out[1]["min_energy"]["goal_posture"]["self_motion_rad"] == 0.0


class NoPlanAwayFromIK:
    """A planner that finds no plan to any goal but ``q_ik`` (isolates the fallback to the IK's posture)."""

    def __init__(self, real: MinEnergyPlanner, q_ik: np.ndarray) -> None:
        self.real, self.q_ik, self.goals = real, q_ik, []

    def plan(self, q0, dq0, q_goal, *args, **kwargs) -> EnergyPlan:
        self.goals.append(np.asarray(q_goal, float).copy())
        if not np.allclose(q_goal, self.q_ik):
            return EnergyPlan(None, math.nan, math.nan, 0.0, 0, 0, "not run", failure="stub: no plan")
        return self.real.plan(q0, dq0, q_goal, *args, **kwargs)


def test_without_a_plan_to_the_chosen_posture_the_reach_plans_to_the_ik_posture(ik_goal):
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    stubs = {v: NoPlanAwayFromIK(gate.energy_planner(v), ik_goal) for v in ("default", "strict", "nominal")}
    gate.energy_planners.update(stubs)
    out = gate.job(TARGET_P_M.tolist(), TARGET_WXYZ.tolist(), "pelvis", START_Q_RAD, "min_energy", LoopConfig(), [])
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    assert me["ran"] == "plan" and me["goal_posture"]["why"].startswith("ik: no plan to the cheapest posture")
    assert np.allclose(out[4], ik_goal)
    assert not np.allclose(stubs["default"].goals[0], ik_goal)  # the chosen posture was tried first
    assert np.allclose(SplineTrajectory.from_dict(out[5]).q_goal_rad, ik_goal)


def test_other_controllers_end_in_the_ik_posture(ik_goal):
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    out = gate.job(TARGET_P_M.tolist(), TARGET_WXYZ.tolist(), "pelvis", START_Q_RAD, "minjerk", LoopConfig(), [])
    assert out[0] == "ok" and np.allclose(out[4], out[1]["ik_solution_rad"]) and "min_energy" not in out[1]


def test_admission_refuses_a_seed_beyond_the_joint_limits_and_follows_a_good_one():
    from safety.admission import AdmissionError, admit

    p, R = _pose(ARM.q_centre_rad)
    from arm.kinematics import matrix_to_quat_wxyz

    quat = matrix_to_quat_wxyz(R).tolist()
    with pytest.raises(AdmissionError) as e:
        admit(ARM, p.tolist(), quat, "pelvis", START_Q_RAD, ik_seed_rad=ARM.q_max_rad + 0.1)
    assert e.value.error == "malformed" and e.value.values["field"] == "ik_seed_rad"
    # seeded with the posture itself, the IK returns it (its first start has zero residual)
    adm = admit(ARM, p.tolist(), quat, "pelvis", START_Q_RAD, ik_seed_rad=ARM.q_centre_rad)
    assert np.allclose(adm.ik.q_rad, ARM.q_centre_rad, atol=1e-12)


#: Service benchmark reach 74 (seed 2026, from home): the IK's posture puts the elbow 15.2 mm
#: from the torso, inside the plan's 23 mm; every variant's plan to it came 0.1 mm inside the
#: admission margin between its nodes, and min-jerk's path, run instead, was stopped by the
#: proximity guard (measured, ``results/energy_service/nominal_n200_v5_ik_posture.json``).
TIGHT_START_Q_RAD = np.array([-0.20865, 0.33323, -0.00113, 0.52421, -1e-05, -4e-05, -5e-05])
TIGHT_P_M = [0.21139, 0.01536, 0.03903]
TIGHT_WXYZ = [0.95028, -0.00485, 0.24037, -0.1979]


def test_a_goal_by_the_body_moves_to_a_posture_that_keeps_the_plans_clearance_and_is_planned():
    cm, lim = CollisionModel(ARM), AdmissionLimits()
    clearance_m = lim.collision_margin_m + MinEnergyPlanner(ARM, POWER).options.clearance_extra_m
    gate = ReachAdmission(ARM, POWER, lim, 0.01)
    out = gate.job(TIGHT_P_M, TIGHT_WXYZ, "pelvis", TIGHT_START_Q_RAD, "min_energy", LoopConfig(), [])
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    gp = me["goal_posture"]
    assert cm.clearance(np.asarray(gp["ik_q_rad"])).distance_m < clearance_m  # the case
    assert gp["why"].startswith("clear:") and me["ran"] == "plan" and me["fallback"] is None
    assert cm.clearance(np.asarray(out[4])).distance_m >= clearance_m
    off = ReachAdmission(ARM, POWER, lim, 0.01, goal_posture=False).job(
        TIGHT_P_M, TIGHT_WXYZ, "pelvis", TIGHT_START_Q_RAD, "min_energy", LoopConfig(), [])
    assert off[0] == "ok" and off[1]["min_energy"]["ran"] == "minjerk"  # without the choice: min-jerk's path
