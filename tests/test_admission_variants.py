"""policy_runtime.admission: the min_energy plan's variants are tried in turn (the default,
with room for a foreign plant; a wider berth; the guard's own rule) before min-jerk's path."""

import math

import numpy as np

from arm import load_arm_model
from arm.kinematics import matrix_to_quat_wxyz
from policy_runtime.admission import PLAN_VARIANTS, ReachAdmission
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan.planner import EnergyPlan
from policy_runtime.loop import LoopConfig
from safety.admission import AdmissionLimits

ARM = load_arm_model()
POWER = build_power_model(ARM)
#: A reach in front of the body, clear of it, from the joint centre [rad].
Q_GOAL_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])


class NoPlan:
    """A planner that finds nothing (isolates admission's chain of variants)."""

    def __init__(self) -> None:
        self.calls = 0

    def plan(self, *args, **kwargs) -> EnergyPlan:
        self.calls += 1
        return EnergyPlan(None, math.nan, math.nan, 0.0, 0, 0, "not run", failure="stub: no plan")


def _job(gate: ReachAdmission) -> tuple:
    p, R = ARM.fk(Q_GOAL_RAD)
    return gate.job(p.tolist(), matrix_to_quat_wxyz(R).tolist(), "pelvis", ARM.q_centre_rad.copy(), "min_energy",
                    LoopConfig(), [])


def test_without_a_default_plan_the_variant_that_asks_less_is_tried_before_min_jerk():
    """No default plan: the wider berth (only stricter: no plan either) is skipped, the guard's
    own rule is planned and runs."""
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    stubs = {v: NoPlan() for v in PLAN_VARIANTS[:-1]}
    gate.energy_planners.update(stubs)  # the default and the wider berth find nothing
    out = _job(gate)
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    assert me["variant"] == "nominal" and me["ran"] == "plan" and me["fallback"] is None
    assert out[5] is not None and out[5]["kind"] == "quintic_bspline"  # the nominal variant's plan runs
    assert stubs["default"].calls == 1 and stubs["strict"].calls == 0


def test_with_no_variant_planning_the_reach_runs_min_jerks_path_and_says_why():
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    gate.energy_planners.update({v: NoPlan() for v in PLAN_VARIANTS})
    out = _job(gate)
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    assert me["ran"] == "minjerk" and me["fallback"] == "no plan: stub: no plan" and out[5] is None
    # the default plans where it can: no variant beyond it
    out = _job(ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01))
    assert out[1]["min_energy"]["variant"] == "default" and out[1]["min_energy"]["ran"] == "plan"


def test_a_plan_whose_rollout_is_not_clear_is_planned_again_with_the_wider_berth(monkeypatch):
    """The default's 100 Hz rollout not clear (forced here: the path check refuses its first
    path, isolating the chain): the wider berth, which asks only more, is planned next and runs."""
    import safety.admission as sa

    calls = []
    check = sa.check_path

    def first_refused(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise sa.AdmissionError("self_collision", "forced: the rollout passes between the nodes")
        return check(*args, **kwargs)

    monkeypatch.setattr(sa, "check_path", first_refused)
    out = _job(ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01))
    assert out[0] == "ok", out
    me = out[1]["min_energy"]
    assert me["variant"] == "strict" and me["ran"] == "plan" and len(calls) == 2


def test_warm_up_builds_every_variant_sharing_one_set_of_libraries():
    """The admission worker warms up at the service's start: every min_energy variant's planner
    exists before the first reach, and they share the warm-start libraries (loaded once)."""
    gate = ReachAdmission(ARM, POWER, AdmissionLimits(), 0.01)
    assert gate.energy_planners == {}
    gate.warm_up()
    assert set(gate.energy_planners) == set(PLAN_VARIANTS)
    libs = [p.libraries for p in gate.energy_planners.values()]
    assert all(lib is libs[0] for lib in libs) and libs[0][True] is not None and libs[0][False] is not None
