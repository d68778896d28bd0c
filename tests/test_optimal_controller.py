"""The ``optimal`` controller (issue 15, deliverable 3): it tracks the energy oracle's plan
from where the plan starts, runs min-jerk (and says why) otherwise, and the service plans
it at admission within its budget."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from policy_runtime.controllers import OPTIMAL_START_TOL_RAD, OptimalController, ReachTarget, TickInput  # noqa: E402
from policy_runtime.trajectory import PiecewiseQuadratic, TrajectoryError  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402

ARM = load_arm_model()
#: A reach in front of the body, clear of it (the tick benchmark's goal).
Q_GOAL_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])


def _tick(q, dq=None, k=0):
    p, R = ARM.fk(q)
    return TickInput(np.asarray(q, float), np.zeros(7) if dq is None else np.asarray(dq, float), p, R, np.zeros(3), k)


def _plan(q0, q1, T=1.0, N=10):
    """A rest-to-rest quadratic-spline plan (constant acceleration, then deceleration)."""
    h = T / N
    t = np.arange(N + 1) * h
    s = np.where(t <= T / 2, 2 * (t / T) ** 2, 1 - 2 * ((T - t) / T) ** 2)
    ds = np.where(t <= T / 2, 4 * t / T**2, 4 * (T - t) / T**2)
    q = q0 + (q1 - q0) * s[:, None]
    dq = (q1 - q0) * ds[:, None]
    return PiecewiseQuadratic(q, dq, np.diff(dq, axis=0) / h, h)


def test_it_tracks_the_plan_then_holds_its_end():
    q0 = np.zeros(7)
    plan = _plan(q0, Q_GOAL_RAD)
    p, R = ARM.fk(Q_GOAL_RAD)
    c = OptimalController(2.5, 0.01)
    c.start(_tick(q0), ReachTarget(p, R, Q_GOAL_RAD, plan))
    assert c.fallback is None and c.planned_duration_s == pytest.approx(1.0)
    for k in (0, 17, 49, 98):
        out = c.act(_tick(q0, k=k))
        np.testing.assert_allclose(out.q_target_rad, plan.position((k + 1) * 0.01), atol=1e-12)
        np.testing.assert_allclose(out.dq_cmd_rad_s, plan.velocity((k + 1) * 0.01), atol=1e-12)
    end = c.act(_tick(q0, k=400))
    np.testing.assert_allclose(end.q_target_rad, Q_GOAL_RAD, atol=1e-12)
    np.testing.assert_allclose(end.dq_cmd_rad_s, 0.0, atol=1e-12)


@pytest.mark.parametrize("case", ["no plan", "moved", "moving"])
def test_without_a_plan_or_away_from_its_start_it_runs_min_jerk_and_says_why(case):
    q0 = np.zeros(7)
    p, R = ARM.fk(Q_GOAL_RAD)
    plan = None if case == "no plan" else _plan(q0, Q_GOAL_RAD)
    q_start = q0 + (2 * OPTIMAL_START_TOL_RAD if case == "moved" else 0.0)
    dq = np.full(7, 0.5) if case == "moving" else None
    c = OptimalController(2.5, 0.01)
    c.start(_tick(q_start, dq), ReachTarget(p, R, Q_GOAL_RAD, plan))
    assert c.plan is None and c.fallback
    assert {"no plan": "no plan", "moved": "from the plan's start", "moving": "moves"}[case] in c.fallback
    out = c.act(_tick(q_start, dq, k=0))  # min-jerk from the measured state: the first step is small
    assert np.max(np.abs(out.q_target_rad - q_start)) < 0.01


def test_a_malformed_plan_is_refused():
    with pytest.raises(TrajectoryError):
        PiecewiseQuadratic(np.zeros((3, 7)), np.zeros((3, 7)), np.zeros((3, 7)), 0.1)
    with pytest.raises(TrajectoryError):
        PiecewiseQuadratic(np.zeros((3, 7)), np.zeros((3, 7)), np.zeros((2, 7)), -0.1)
    with pytest.raises(TrajectoryError):
        PiecewiseQuadratic.from_dict({"q_rad": [[0.0] * 7] * 2})


def _reach_body(**extra):
    p, R = ARM.fk(Q_GOAL_RAD)
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "controller": "optimal", **extra}


@pytest.mark.timeout(240)
@pytest.mark.parametrize("budget_s, ran", [(20.0, "plan"), (0.01, "minjerk")])
def test_the_service_plans_at_admission_and_records_what_ran(tmp_path, budget_s, ran):
    """MuJoCo backend: an optimal reach is planned in the admission worker (8 intervals,
    CasADi's virtual machine) and settles at the pose; with no time to plan it runs min-jerk,
    and both the admission and the result say so."""
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   optimal_intervals=8, optimal_budget_s=budget_s))
    m.start()
    try:
        client = TestClient(create_app(m))
        r = client.post("/reach?wait=true", json=_reach_body())
        assert r.status_code == 200, r.text
        rec = r.json()
        assert rec["status"] == "succeeded", (rec["reason"], rec.get("result"))
        opt = rec["admission"]["optimal"]
        assert rec["result"]["optimal"]["ran"] == ran
        if ran == "plan":
            assert opt["fallback"] is None and opt["duration_s"] > 0
            assert rec["admission"]["planned_path"]["controller"] == "optimal"
        else:
            assert opt["fallback"].startswith("not solved") and opt["duration_s"] is None
            assert rec["result"]["optimal"]["fallback"] == "no plan"
    finally:
        m.close()


def test_the_loop_evaluation_plans_every_episode_and_settles():
    """``g1reach eval --controller optimal`` on the service's loop over the perfect tracker."""
    from training.dynamics_eval import run_loop_episodes
    from policy_runtime.oracle.problem import OracleOptions
    from training.targets import sample_target_set

    m = run_loop_episodes("optimal", sample_target_set(ARM, 2, 2026), "kinematic", arm=ARM, progress=False,
                          collisions=False, oracle_options=OracleOptions(intervals=8))
    assert m["optimal"]["planned"] == 2 and m["optimal"]["fallbacks"] == {}
    assert m["settled_success_rate"] == 1.0
    assert m["settled_energy_absolute_j"]["mean"] > m["settled_energy_j"]["mean"]  # + the baseline x duration


def test_a_plan_that_hits_the_body_is_dropped_and_the_reach_admitted_on_min_jerks_path():
    """The oracle knows no collision model: admission checks the plan's path, and when it
    collides the reach is admitted on min-jerk's path instead (no plan sent), saying why."""
    from policy_runtime.loop import LoopConfig
    from policy_runtime.oracle.planner import OptimalPlan
    from safety.admission import AdmissionLimits
    from service import admission_worker as aw

    aw.admission_init(None, None, AdmissionLimits(), 0.01)
    q_now = ARM.q_centre_rad.copy()
    q_body = np.array([0.0, -1.2, 0.0, 0.5, 0.0, 0.0, 0.0])  # the hand inside the torso (clearance -0.12 m)

    class CollidingPlanner:  # rest to rest through q_body, then to the goal (1.5 s each, within 2.5 rad/s)
        def plan(self, q0, q1):
            a, b = _plan(q0, q_body, T=1.5, N=10), _plan(q_body, q1, T=1.5, N=10)
            through = PiecewiseQuadratic(np.vstack([a.q_rad, b.q_rad[1:]]), np.vstack([a.dq_rad_s, b.dq_rad_s[1:]]),
                                         np.vstack([a.ddq_rad_s2, b.ddq_rad_s2]), a.h_s)
            return OptimalPlan(through, "Solve_Succeeded", 0.1, 10, 1.0, None)

    aw.worker_admission().optimal_planner = CollidingPlanner()
    p, R = ARM.fk(Q_GOAL_RAD)
    out = aw.admission_job(p.tolist(), matrix_to_quat_wxyz(R).tolist(), "pelvis", q_now, "optimal", LoopConfig(), [])
    assert out[0] == "ok", out
    report, plan = out[1], out[5]
    assert plan is None
    assert report["optimal"]["fallback"].startswith("the plan collides (self_collision")
    assert report["planned_path"]["min_clearance_m"] > 0
    # a plan that stays clear is kept
    aw.worker_admission().optimal_planner = type("Clear", (), {"plan": lambda self, q0, q1: OptimalPlan(
        _plan(q0, q1), "Solve_Succeeded", 0.1, 10, 1.0, None)})()
    out = aw.admission_job(p.tolist(), matrix_to_quat_wxyz(R).tolist(), "pelvis", q_now, "optimal", LoopConfig(), [])
    assert out[0] == "ok" and out[5] is not None and out[1]["optimal"]["fallback"] is None
