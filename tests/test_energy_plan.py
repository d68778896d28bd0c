"""The min_energy planner (issue 26): the spline's ends, the analytic gradients against
finite differences, limits and clearance at 100 Hz, plans from motion, stated failures,
the SQP and the warm-start library, and the controller's start blending."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arm import load_arm_model
from arm.collision import CollisionModel
from policy_runtime.controllers import BLEND_MAX_OFFSET_RAD, BLEND_TIME_S, MinEnergyController, ReachTarget, TickInput
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner, PlanOptions
from policy_runtime.energy_plan.problem import Boundary, MinEnergyProblem
from policy_runtime.energy_plan.spline import SplineBasis, SplineError, SplineTrajectory
from policy_runtime.energy_plan.sqp import solve_sqp
from policy_runtime.energy_plan.warm_start import WarmStartError, load_library, save_library
from policy_runtime.minjerk import plan_min_jerk
from safety.admission import AdmissionLimits

ARM = load_arm_model()
POWER = build_power_model(ARM)
DT_S = 0.01
#: A reach in front of the body, clear of it (the tick benchmark's goal) from the joint centre.
Q_GOAL_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])
PLANNER = MinEnergyPlanner(ARM, POWER, library=None)


def _absolute_j(tau: np.ndarray, dq: np.ndarray) -> float:
    """Absolute arm energy [J] of a 100 Hz series (power.metrics: net + the eq:delta_tau baseline)."""
    return float(np.sum(POWER.power_w(tau, dq) + POWER.baseline_w) * DT_S)


def test_the_spline_meets_its_boundary_state_also_from_motion():
    dq0 = np.array([0.4, -0.2, 0.1, 0.3, 0.0, -0.1, 0.05])
    plan = PLANNER.plan(ARM.q_centre_rad, dq0, Q_GOAL_RAD, 3.6)
    assert plan.failure is None, plan.failure
    tr = plan.trajectory
    np.testing.assert_allclose(tr.position(0.0), ARM.q_centre_rad, atol=1e-12)
    np.testing.assert_allclose(tr.velocity(0.0), dq0, atol=1e-9)
    np.testing.assert_allclose(tr.acceleration(0.0), 0.0, atol=1e-8)
    T = tr.duration_s
    np.testing.assert_allclose(tr.position(T - 1e-9), Q_GOAL_RAD, atol=1e-8)
    np.testing.assert_allclose(tr.velocity(T - 1e-9), 0.0, atol=1e-6)
    np.testing.assert_allclose(tr.position(T + 1.0), Q_GOAL_RAD, atol=1e-12)  # stays at the goal
    assert 0 < T <= 3.6 - 0.3 + 1e-9  # the cap less the settle allowance


def test_gradients_match_central_differences():
    """Energy gradient, torque Jacobian and clearance Jacobian against central differences
    (h = 1e-6: truncation ~h^2 |f'''| and rounding ~1e-16 |f| / h, both below 1e-7 of the
    largest entry here); the approach row's Jacobian is Gauss-Newton (the distance's own
    curvature dropped) and within 10 %."""
    rng = np.random.default_rng(3)
    b = Boundary(np.full(7, 0.1), rng.normal(0, 0.3, 7), np.full(7, 0.1) + rng.normal(0, 0.5, 7))
    pr = MinEnergyProblem(ARM, POWER, PLANNER.basis, b, 0.02, collision=CollisionModel(ARM), clearance_m=0.02,
                          guard_margin_m=0.01, guard_lookahead_s=0.1, activation_m=10.0)
    z = pr.pack(PLANNER.straight_start(b) + rng.normal(0, 0.05, (pr.n_free, 7)), 1.7)
    ev = pr.evaluate(z)
    h = 1e-6
    fd = {k: [] for k in ("E", "tau", "clear", "approach")}
    for i in range(len(z)):
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        ep, em = pr._evaluate(zp), pr._evaluate(zm)
        fd["E"].append((ep.energy_j - em.energy_j) / (2 * h))
        fd["tau"].append((ep.tau - em.tau) / (2 * h))
        fd["clear"].append((ep.clear_d - em.clear_d) / (2 * h))
        fd["approach"].append((ep.approach - em.approach) / (2 * h))
    g = np.array(fd["E"])
    assert np.max(np.abs(g - ev.grad)) < 1e-6 * np.max(np.abs(g))
    tj = np.moveaxis(np.array(fd["tau"]), 0, -1)
    assert np.max(np.abs(tj - ev.tau_jac)) < 1e-6 * np.max(np.abs(tj))
    cj = np.array(fd["clear"]).T
    assert np.max(np.abs(cj - ev.clear_jac)) < 1e-6 * np.max(np.abs(cj))
    aj = np.array(fd["approach"]).T
    assert np.max(np.abs(aj - ev.approach_jac)) < 0.1 * np.max(np.abs(aj))
    # the torques are the arm model's RNEA
    for m in (0, 7, len(ev.tau) - 1):
        np.testing.assert_allclose(ev.tau[m], ARM.rnea(ev.q[m], ev.dq[m], ev.ddq[m]), atol=1e-12)


def test_a_plan_keeps_every_limit_on_the_100_hz_grid_and_spends_less_than_min_jerk():
    q0 = ARM.q_centre_rad
    plan = PLANNER.plan(q0, np.zeros(7), Q_GOAL_RAD, 3.6)
    assert plan.failure is None, plan.failure
    t = np.arange(0.0, plan.duration_s, DT_S)
    q, dq, ddq = plan.trajectory.position(t), plan.trajectory.velocity(t), plan.trajectory.acceleration(t)
    tau = ARM.rnea_batch(q, dq, ddq)
    assert np.all(np.abs(dq) <= ARM.dq_max_rad_s)
    assert np.all(np.abs(tau) <= ARM.torque_limit_nm)
    assert np.all(q >= ARM.q_min_rad) and np.all(q <= ARM.q_max_rad)
    # min-jerk at the speed limit, the same power model on the same grid
    mj = plan_min_jerk(q0, Q_GOAL_RAD, float(ARM.dq_max_rad_s[0]))
    tm = np.arange(0.0, float(mj.duration_s[0]), DT_S)
    qm = np.stack([mj.position(x)[0] for x in tm])
    dqm = np.stack([mj.velocity(x)[0] for x in tm])
    ddqm = np.gradient(dqm, DT_S, axis=0)
    e_mj = _absolute_j(ARM.rnea_batch(qm, dqm, ddqm), dqm)
    e_plan = _absolute_j(tau, dq)
    assert e_plan < e_mj
    assert e_plan == pytest.approx(plan.energy_j, rel=0.03)  # Simpson on 20 intervals vs the 100 Hz sum


def test_a_path_through_the_body_goes_around_it():
    """Between two poses clear of the body whose straight (min-jerk-shaped) path passes
    7.6 cm through it (found by a seeded search), the plan keeps the admission margin at
    every 100 Hz step."""
    col = CollisionModel(ARM)
    lim = AdmissionLimits()
    q0 = np.array([-2.36, 0.46, -2.13, 1.61, 0.0, 0.0, 0.0])
    q1 = np.array([1.37, 0.34, -2.36, -0.05, 0.0, 0.0, 0.0])
    clear = Clearances(col, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    assert col.clearance(q0).distance_m > lim.collision_margin_m and col.clearance(q1).distance_m > lim.collision_margin_m
    mj = plan_min_jerk(q0, q1, float(ARM.dq_max_rad_s[0]))  # the straight path
    d_straight = min(col.clearance(mj.position(t)[0]).distance_m for t in np.arange(0.0, float(mj.duration_s[0]), DT_S))
    plan = PLANNER.plan(q0, np.zeros(7), q1, 3.6, clear)
    assert plan.failure is None, plan.failure
    d = min(col.clearance(q).distance_m for q in plan.trajectory.sample(DT_S))
    assert d_straight < -0.05 and d >= lim.collision_margin_m


def test_an_impossible_cap_is_a_stated_failure_not_an_exception():
    p = PLANNER.plan(ARM.q_centre_rad, np.zeros(7), Q_GOAL_RAD, 0.2)
    assert p.trajectory is None and "below the shortest plan" in p.failure
    far = np.clip(ARM.q_centre_rad + 2.0, ARM.q_min_rad, ARM.q_max_rad)
    p = PLANNER.plan(ARM.q_min_rad + 0.05, np.zeros(7), far, 0.8)  # too far for 0.5 s at 2.5 rad/s
    assert p.trajectory is None and p.failure.startswith("no plan satisfies")


def test_the_sqp_solves_a_constrained_problem_to_its_known_optimum():
    """min (x - 2)^2 + (y - 1)^2 s.t. x^2 + y^2 <= 1: the optimum is (2, 1) / sqrt(5)."""
    def objective(z):
        return float((z[0] - 2) ** 2 + (z[1] - 1) ** 2), np.array([2 * (z[0] - 2), 2 * (z[1] - 1)]), 2 * np.eye(2)

    def rows(z):
        return np.array([1 - z @ z]), np.array([[-2 * z[0], -2 * z[1]]])

    r = solve_sqp(objective, rows, np.zeros(2), np.full(2, -5.0), np.full(2, 5.0), np.zeros(1, bool), max_iter=100,
                  step_tol=1e-9, decrease_tol_j=1e-12)
    assert r.status == "converged"
    np.testing.assert_allclose(r.z, np.array([2.0, 1.0]) / np.sqrt(5.0), atol=1e-5)
    assert r.violation <= 2e-4


def test_the_warm_start_library_is_checked_and_speeds_the_plan(tmp_path):
    q0s = np.stack([ARM.q_centre_rad] * 3)
    q1s = np.stack([Q_GOAL_RAD, Q_GOAL_RAD + 0.1, Q_GOAL_RAD - 0.1])
    slow = MinEnergyPlanner(ARM, POWER, PlanOptions(max_iter=80), library=None)
    plans = [slow.plan(q0s[i], np.zeros(7), q1s[i], 3.6) for i in range(3)]
    dX = np.array([p.trajectory.ctrl_rad[3:-3] - slow.straight_start(Boundary(q0s[i], np.zeros(7), q1s[i]))
                   for i, p in enumerate(plans)])
    path = tmp_path / "lib.npz"
    save_library(path, q0s, q1s, dX, [p.duration_s for p in plans], {"n_ctrl": 16})
    lib = load_library(path, n_ctrl=16)
    assert len(lib) == 3
    fast = MinEnergyPlanner(ARM, POWER, PlanOptions(max_iter=6), library=lib)
    cold = MinEnergyPlanner(ARM, POWER, PlanOptions(max_iter=6), library=None)
    q_goal = Q_GOAL_RAD + 0.05
    e_fast = fast.plan(ARM.q_centre_rad, np.zeros(7), q_goal, 3.6).energy_j
    e_cold = cold.plan(ARM.q_centre_rad, np.zeros(7), q_goal, 3.6).energy_j
    e_conv = slow.plan(ARM.q_centre_rad, np.zeros(7), q_goal, 3.6).energy_j
    assert e_fast - e_conv < e_cold - e_conv  # six iterations from the neighbours get closer
    with pytest.raises(WarmStartError, match="n_ctrl"):
        load_library(path, n_ctrl=12)
    card = json.loads((tmp_path / "lib.npz.json").read_text())
    card["sha256"] = "0" * 64
    (tmp_path / "lib.npz.json").write_text(json.dumps(card))
    with pytest.raises(WarmStartError, match="sha256"):
        load_library(path)


def _tick(q, dq=None, k=0):
    p, R = ARM.fk(q)
    return TickInput(np.asarray(q, float), np.zeros(7) if dq is None else np.asarray(dq, float), p, R, np.zeros(3), k)


def test_the_controller_blends_a_start_offset_out_and_falls_back_beyond_it():
    plan = PLANNER.plan(ARM.q_centre_rad, np.zeros(7), Q_GOAL_RAD, 3.6).trajectory
    p, R = ARM.fk(Q_GOAL_RAD)
    target = ReachTarget(p, R, Q_GOAL_RAD, None, plan)
    off = np.full(7, 0.05)
    c = MinEnergyController(2.5, DT_S, ARM)
    c.start(_tick(ARM.q_centre_rad + off), target)
    assert c.fallback is None
    first = c.act(_tick(ARM.q_centre_rad + off, k=0))
    assert np.max(np.abs(first.q_target_rad - (ARM.q_centre_rad + off))) < 0.01  # starts where the arm is
    # the blend lasts BLEND_TIME_S, or the whole plan if that is shorter
    k_late = int(np.ceil(min(BLEND_TIME_S, plan.duration_s) / DT_S))
    late = c.act(_tick(Q_GOAL_RAD, k=k_late))
    np.testing.assert_allclose(late.q_target_rad, plan.position((k_late + 1) * DT_S), atol=1e-12)  # offset gone
    assert first.tau_ff_nm is not None and np.all(np.isfinite(first.tau_ff_nm))
    far = MinEnergyController(2.5, DT_S, ARM)
    far.start(_tick(ARM.q_centre_rad + 2 * BLEND_MAX_OFFSET_RAD), target)
    assert far.plan is None and "from the plan's start" in far.fallback
    none = MinEnergyController(2.5, DT_S)
    none.start(_tick(ARM.q_centre_rad), ReachTarget(p, R, Q_GOAL_RAD))
    assert none.fallback == "no plan"


def test_the_controller_feeds_forward_the_plan_s_torque_less_gravity():
    """Mid-plan the feed-forward is RNEA(q, dq, ddq) - g(q) plus the joints' friction at the
    reference speed (the loop adds gravity at the measured state). Exact: the same Pinocchio
    calls and the same arithmetic (1e-12 N m)."""
    plan = PLANNER.plan(ARM.q_centre_rad, np.zeros(7), Q_GOAL_RAD, 3.6).trajectory
    p, R = ARM.fk(Q_GOAL_RAD)
    c = MinEnergyController(2.5, DT_S, ARM)
    c.start(_tick(ARM.q_centre_rad), ReachTarget(p, R, Q_GOAL_RAD, None, plan))
    k = int(0.5 * plan.duration_s / DT_S)
    out = c.act(_tick(plan.position(k * DT_S), plan.velocity(k * DT_S), k=k))
    t = np.array((k + 1) * DT_S)
    q, dq, ddq = plan.position(t), plan.velocity(t), plan.acceleration(t)
    friction = ARM.friction_torque(dq)[0]
    assert np.max(np.abs(friction)) > 0.05  # moving: the friction is in it
    np.testing.assert_allclose(out.tau_ff_nm, ARM.rnea(q, dq, ddq) - ARM.gravity_torque(q) + friction, atol=1e-12)


def test_a_malformed_trajectory_is_refused():
    with pytest.raises(SplineError):
        SplineTrajectory(np.zeros((4, 7)), 1.0)
    with pytest.raises(SplineError):
        SplineTrajectory(np.zeros((16, 7)), -1.0)
    with pytest.raises(SplineError):
        SplineTrajectory.from_dict({"kind": "other"})
    assert SplineTrajectory.from_dict(SplineTrajectory(np.ones((16, 7)), 2.0).to_dict()).duration_s == 2.0
    with pytest.raises(SplineError):
        SplineBasis(6, np.linspace(0, 1, 5)).knots


#: A short reach of the service benchmark (``results/energy_service/nominal_n200.json``,
#: target 0: from home to the apple box, 0.65 rad at most): the least energy is to go fast
#: (holding the arm against gravity costs ~5 W), which a start at the library's 1.5 s missed.
Q_SHORT_START_RAD = np.array([-0.21, 0.2714, 0.1032, 0.5133, 0.1045, 0.0043, -0.059])
Q_SHORT_GOAL_RAD = np.array([-0.1522, 0.1314, 0.0704, -0.1383, 0.1251, 0.2066, 0.1042])


def test_the_objective_alone_equals_the_full_evaluation():
    problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, Boundary(Q_SHORT_START_RAD, np.zeros(7), Q_SHORT_GOAL_RAD),
                               0.02)
    for T in (0.4, 1.0, 2.5):
        z = problem.pack(PLANNER.straight_start(problem.boundary), T)
        ev = problem.evaluate(z)
        energy_j, tau_ratio = problem.evaluate_energy(z)
        # the same sums in another order: agree to a few ulps of the ~10 J total
        assert energy_j == pytest.approx(ev.energy_j, rel=1e-12)
        assert tau_ratio == pytest.approx(float(np.max(np.abs(ev.tau) / ARM.torque_limit_nm)), rel=1e-12)


@pytest.mark.parametrize("dq0", [np.zeros(7), np.array([0.3, -0.2, 0.1, 0.4, 0.0, -0.1, 0.2])])
def test_the_energy_at_many_durations_equals_the_objective_at_each(dq0):
    """At rest the inverse dynamics are split into their T^-2 and T^0 parts (one RNEA pass);
    from motion the control points move with T and each duration is evaluated: both equal
    :meth:`evaluate_energy` to rounding (the same products summed in another order)."""
    problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, Boundary(Q_SHORT_START_RAD, dq0, Q_SHORT_GOAL_RAD), 0.02)
    X = PLANNER.straight_start(problem.boundary)
    Ts = np.array([0.35, 0.8, 1.7, 3.3])
    energy_j, tau_ratio = problem.energy_at_durations(X, Ts)
    for T, e, r in zip(Ts, energy_j, tau_ratio):
        e_ref, r_ref = problem.evaluate_energy(problem.pack(X, T))
        assert e == pytest.approx(e_ref, rel=1e-12) and r == pytest.approx(r_ref, rel=1e-12)


def test_a_start_slower_than_the_estimate_s_rest_speed_is_estimated_at_rest():
    """Below ``ESTIMATE_REST_SPEED_RAD_S`` the estimate is the at-rest one (the same split,
    bit for bit); above it, each duration's own evaluation with the measured speed."""
    from policy_runtime.energy_plan.problem import ESTIMATE_REST_SPEED_RAD_S

    Ts = np.array([0.35, 0.8, 1.7, 3.3])
    X = PLANNER.straight_start(Boundary(Q_SHORT_START_RAD, np.zeros(7), Q_SHORT_GOAL_RAD))

    def estimate(dq0):
        problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, Boundary(Q_SHORT_START_RAD, dq0, Q_SHORT_GOAL_RAD), 0.02)
        return problem, problem.energy_at_durations(X, Ts)

    _, (rest_j, rest_ratio) = estimate(np.zeros(7))
    holding = np.array([0.004, -0.003, 0.002, 0.005, 0.0, -0.001, 0.002])  # rad/s: a holding arm's measured speed
    problem, (slow_j, slow_ratio) = estimate(holding)
    _, (noisy_j, _) = estimate(np.full(7, 0.9 * ESTIMATE_REST_SPEED_RAD_S))
    np.testing.assert_array_equal(slow_j, rest_j)
    np.testing.assert_array_equal(slow_ratio, rest_ratio)
    # the plan itself keeps the measured speed: its evaluation differs from the at-rest estimate
    # (the start's kinetic energy alone is ~1e-6 J here: only not bit for bit)
    assert problem.evaluate_energy(problem.pack(X, Ts[1]))[0] != rest_j[1]
    # below the threshold the estimate is at rest; above it the measured speed counts
    moving = np.full(7, 1.5 * ESTIMATE_REST_SPEED_RAD_S)
    problem, (moving_j, _) = estimate(moving)
    np.testing.assert_array_equal(noisy_j, rest_j)
    for T, e in zip(Ts, moving_j):
        assert e == pytest.approx(problem.evaluate_energy(problem.pack(X, T))[0], rel=1e-12)
    assert not np.array_equal(moving_j, rest_j)


def test_the_mechanical_term_is_the_arm_s_energy_change_exactly():
    """The objective takes the integral of tau . dq as E_goal - E_start (kinetic plus potential,
    Pinocchio), which the plan's own torque and speed integrate to along the spline (trapezoid
    at 20 000 points: its error ~ (T / N)^2 |d2/dt2 (tau . dq)| T / 12 ~ 1e-8 J here); the node
    sum it replaces is off by more than that."""
    import pinocchio as pin

    import policy_runtime.energy_plan.problem as problem_module

    dq0 = np.array([0.3, -0.2, 0.1, 0.4, 0.0, -0.1, 0.2])
    b = Boundary(Q_SHORT_START_RAD, dq0, Q_SHORT_GOAL_RAD)
    problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, b, 0.02)
    z = problem.pack(PLANNER.straight_start(b), 1.2)
    P, _ = problem.control_points(z)
    tr = SplineTrajectory(P, 1.2)
    t = np.linspace(0.0, 1.2, 20001)
    q, dq, ddq = tr.position(t), tr.velocity(t), tr.acceleration(t)
    work_j = float(np.trapezoid(np.einsum("ki,ki->k", np.array([ARM.rnea(*x) for x in zip(q, dq, ddq)]), dq), t))
    data = ARM.model.createData()
    change_j = (pin.computePotentialEnergy(ARM.model, data, Q_SHORT_GOAL_RAD)
                - pin.computePotentialEnergy(ARM.model, data, Q_SHORT_START_RAD)
                - pin.computeKineticEnergy(ARM.model, data, Q_SHORT_START_RAD, dq0))
    assert work_j == pytest.approx(change_j, abs=1e-6)
    ev = problem.evaluate(z)
    rest_j = 1.2 * float(problem.w @ problem._power_w(ev.tau, ev.dq, np.sqrt(ev.dq ** 2 + 0.02 ** 2) - 0.02,
                                                     np.zeros(7)))
    assert ev.energy_j == pytest.approx(rest_j + change_j, rel=1e-12)
    nodes_j = 1.2 * float(problem.w @ np.einsum("mi,mi->m", ev.tau, ev.dq))
    assert abs(nodes_j - change_j) > 1e-4  # what the exact term removes (the node sum's error)
    try:  # the node sum where asked for
        problem_module.EXACT_MECHANICAL = False
        summed = MinEnergyProblem(ARM, POWER, PLANNER.basis, b, 0.02).evaluate(z).energy_j
    finally:
        problem_module.EXACT_MECHANICAL = True
    assert summed == pytest.approx(rest_j + nodes_j, rel=1e-12)


#: Envelope target 20 of seed 2026 (60 drawn) from home: its first start lowers its energy a
#: few mm into a soft clearance row by its last iterate (measured 2026-12-22) [rad].
Q_SOFT_ROW_GOAL_RAD = np.array([-0.388397, 0.358275, -0.29248, -0.225429, 0.49093, -0.618953, -0.448363])


def test_a_start_that_ends_inside_a_soft_row_keeps_its_best_feasible_iterate():
    """The SQP returns the lowest-energy feasible iterate when its last one is infeasible
    (``best_feasible``): the plan comes from the first start, clear on the 100 Hz grid by
    admission's own path check, instead of the next starts."""
    from safety.admission import check_path

    lim = AdmissionLimits()
    coll = CollisionModel(ARM)
    clear = Clearances(coll, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    plan = MinEnergyPlanner(ARM, POWER).plan(ARM.q_centre_rad, np.zeros(7), Q_SOFT_ROW_GOAL_RAD, 3.6, clear)
    assert plan.failure is None
    assert plan.status == "best_feasible" and plan.starts == 1
    check_path(ARM, coll, plan.trajectory.sample(DT_S), DT_S, lim.collision_margin_m, lim.guard_margin_m,
               lim.guard_lookahead_s)


def test_plan_options_refuse_a_retry_budget_of_nothing():
    from policy_runtime.energy_plan.planner import PlanOptionsError

    with pytest.raises(PlanOptionsError):
        PlanOptions(retry_max_iter=0)
    with pytest.raises(PlanOptionsError):
        PlanOptions(trust_radius0=0.0)


def test_the_duration_scan_finds_the_fast_reach_the_iterations_alone_do_not():
    """With the shipped library and the body's clearance, as in the service: the plan with
    the duration scan spends no more than the straight spline at its fastest (the scan's
    first grid point), and less than the plan without the scan, which stayed near its start's
    long duration. On a budget of 12 iterations (the default's until 2026-12-22): with 24 the
    SQP alone gets there as well (3.70 vs 3.69 J, measured), the scan then saves iterations."""
    coll = CollisionModel(ARM)
    lim = AdmissionLimits()
    clear = Clearances(coll, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    scanned = MinEnergyPlanner(ARM, POWER, PlanOptions(max_iter=12)).plan(Q_SHORT_START_RAD, np.zeros(7),
                                                                          Q_SHORT_GOAL_RAD, 3.6, clear)
    unscanned = MinEnergyPlanner(ARM, POWER, PlanOptions(duration_scan=0, max_iter=12)).plan(
        Q_SHORT_START_RAD, np.zeros(7), Q_SHORT_GOAL_RAD, 3.6, clear)
    assert scanned.failure is None and unscanned.failure is None
    mj = plan_min_jerk(Q_SHORT_START_RAD, Q_SHORT_GOAL_RAD, float(ARM.dq_max_rad_s[0]))
    problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, Boundary(Q_SHORT_START_RAD, np.zeros(7), Q_SHORT_GOAL_RAD),
                               0.02)
    straight_fast_j, _ = problem.evaluate_energy(problem.pack(PLANNER.straight_start(problem.boundary),
                                                              float(mj.duration_s[0])))
    assert scanned.energy_j <= straight_fast_j * (1 + 1e-9)
    # measured: 4.0 vs 4.8 J and 0.45 vs 0.84 s (the library built without the body's rows,
    # before 2026-12-21: 4.0 vs 5.1 J, 0.45 vs 1.54 s); margins far above any kernel's rounding
    assert scanned.energy_j < 0.9 * unscanned.energy_j
    assert scanned.duration_s < 0.75 * unscanned.duration_s


#: A reach that swings the hand down past the left hip (issue 10's randomised plant, target
#: 162 of seed 2026: the start, and admission's IK goal) [rad].
Q_HIP_START_RAD = np.array([0.25, 0.89, 0.31, 0.619, -0.282, 0.195, -0.389])
Q_HIP_GOAL_RAD = np.array([-1.068, -0.111, 0.029, 1.173, -0.661, 0.2, -0.139])


def test_a_plan_past_the_hip_leaves_a_faster_plant_room_before_the_guard():
    """The guard stops the arm where d - L x closing speed < its margin (L = 0.1 s). A foreign
    plant closes in faster than the plan (on issue 10's randomised plant the hand reached
    the hip at 1.06 m/s from 109 mm where the plan closed at 0.85 m/s, and the guard
    stopped it): on its whole 100 Hz path the plan keeps d - k L closing >= the guard's
    margin for the planner's k. Before, the approach rows were only evaluated within 6 cm
    of the body, and this plan closed on the hip at 1.04 m/s from 123 mm (-34 mm at k L)."""
    coll = CollisionModel(ARM)
    lim = AdmissionLimits()
    clear = Clearances(coll, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    options = PlanOptions()
    plan = MinEnergyPlanner(ARM, POWER, options).plan(Q_HIP_START_RAD, np.zeros(7), Q_HIP_GOAL_RAD, 3.6, clear)
    assert plan.failure is None
    tr = plan.trajectory
    t = np.arange(0.0, tr.duration_s, DT_S)
    q, dq = tr.position(t), tr.velocity(t)
    h = 1e-5  # [s]: a forward difference of the distances along the motion (error ~h |d''| ~1e-5 m/s)
    d = np.array([coll.distances(x) for x in q])
    closing = np.array([(coll.distances(x) - coll.distances(x + h * v)) / h for x, v in zip(q, dq)])
    predicted = d - options.approach_lookahead_factor * lim.guard_lookahead_s * np.maximum(closing, 0.0)
    assert predicted.min() >= lim.guard_margin_m  # measured: 13.7 mm; the nodes keep 23 mm


#: A reach that starts 15.6 mm from the left hip (issue 10's randomised plant, target 91 of
#: 240, seed 2026: the start and admission's IK goal) [rad].
Q_BESIDE_HIP_START_RAD = np.array([0.148, -0.0389, -0.2497, 0.8158, -0.1178, -0.2633, -0.4231])
Q_BESIDE_HIP_GOAL_RAD = np.array([-2.0359, 0.7992, 0.7312, 1.2841, -0.9039, 0.0665, -1.2542])


def test_a_reach_that_starts_beside_the_body_leaves_it_before_it_travels():
    """A start closer than the plan's clearance (15 mm margin + 8 mm) may come no closer than
    itself less 1 mm at first; after the first END_RAMP of the plan the full clearance holds
    again. Before, the relaxed bound held for the whole plan: this one moved along the hip
    at 15-17 mm, where a foreign plant's tracking error and speed noise made the guard stop it."""
    from policy_runtime.energy_plan.problem import END_RAMP
    from safety.admission import PATH_START_SLACK_M

    coll = CollisionModel(ARM)
    lim = AdmissionLimits()
    clear = Clearances(coll, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    options = PlanOptions()
    plan = MinEnergyPlanner(ARM, POWER, options).plan(Q_BESIDE_HIP_START_RAD, np.zeros(7), Q_BESIDE_HIP_GOAL_RAD,
                                                      3.6, clear)
    assert plan.failure is None
    tr = plan.trajectory
    t = np.arange(0.0, tr.duration_s, DT_S)
    d = np.array([coll.clearance(q).distance_m for q in tr.position(t)])
    full_m = lim.collision_margin_m + options.clearance_extra_m
    assert d[0] < full_m - 0.005  # the premise: it starts inside the plan's clearance
    assert d.min() >= d[0] - PATH_START_SLACK_M - 1e-4  # 0.1 mm: between the nodes (measured 0)
    # past the ramp the full clearance, less what the 100 Hz path loses between the nodes
    # (measured: 23.0 mm, the bound; before: 17.3 mm)
    assert d[t >= END_RAMP * tr.duration_s].min() >= full_m - 0.002


def test_plans_with_and_without_the_body_start_from_their_own_library():
    """Two warm-start libraries are shipped: reaches solved around the G1's body for plans with
    its clearance rows (the service's), and without them for the arm alone (the paper's tables,
    the oracle); each is refused where the other is asked for, and the planner picks by the
    plan's rows."""
    from policy_runtime.energy_plan.warm_start import default_library_path

    body, alone = load_library(with_body=True), load_library(with_body=False)
    assert body.card["clearances"] is not None and alone.card["clearances"] is None
    with pytest.raises(WarmStartError, match="without the body"):
        load_library(default_library_path(with_body=False), with_body=True)
    with pytest.raises(WarmStartError, match="with the body"):
        load_library(default_library_path(with_body=True), with_body=False)
    planner = MinEnergyPlanner(ARM, POWER)
    assert planner.library_for(True).card["sha256"] == body.card["sha256"]
    assert planner.library_for(False).card["sha256"] == alone.card["sha256"]


def test_a_library_start_worse_where_it_starts_goes_after_the_straight_one(tmp_path):
    """With the body's clearance rows the planner runs the straight start first where it is
    no worse where it starts (no more energy, no larger violation) than the library's: a
    library whose neighbours are far off this reach gives the very plan of no library at
    all, from one start; one that is good goes first."""
    q0, q_goal = ARM.q_centre_rad, Q_GOAL_RAD
    lim = AdmissionLimits()
    clear = Clearances(CollisionModel(ARM), lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
    straight = PLANNER.straight_start(Boundary(q0, np.zeros(7), q_goal))
    bad = np.full((1,) + straight.shape, 0.6)  # every free control point 0.6 rad off [rad]
    path = tmp_path / "far.npz"
    save_library(path, q0[None], q_goal[None], bad, [2.5], {"n_ctrl": 16})
    far = MinEnergyPlanner(ARM, POWER, library=load_library(path, n_ctrl=16)).plan(q0, np.zeros(7), q_goal, 3.6, clear)
    cold = PLANNER.plan(q0, np.zeros(7), q_goal, 3.6, clear)
    assert far.failure is None and far.starts == 1
    assert far.energy_j == cold.energy_j and far.duration_s == cold.duration_s
    # a library of this reach's own converged plan goes first and ends no higher than the straight start's plan
    conv = MinEnergyPlanner(ARM, POWER, PlanOptions(max_iter=80), library=None).plan(q0, np.zeros(7), q_goal, 3.6, clear)
    good = np.array([conv.trajectory.ctrl_rad[3:-3] - straight])
    path = tmp_path / "own.npz"
    save_library(path, q0[None], q_goal[None], good, [conv.duration_s], {"n_ctrl": 16})
    own = MinEnergyPlanner(ARM, POWER, library=load_library(path, n_ctrl=16)).plan(q0, np.zeros(7), q_goal, 3.6, clear)
    # no higher, to the SQP's decrease tolerance (1e-4 J: with 24 iterations both plans converge
    # to the same optimum, 3e-9 J apart, the library's start stored in float32)
    assert own.starts == 1 and own.energy_j <= cold.energy_j + 1e-4


def test_the_screened_pair_distances_are_the_full_ones_wherever_a_pair_can_bind():
    """A node's pair distances are read back only where the Lipschitz bound of the node's
    reference configuration lets a pair come within its bound: every pair read equals the full
    computation, and every pair left out (inf) is truly farther than its bound (a property of
    ``CollisionModel.motion_bounds``, checked on random configurations near and far)."""
    coll = CollisionModel(ARM)
    lim = AdmissionLimits()
    problem = MinEnergyProblem(ARM, POWER, PLANNER.basis, Boundary(ARM.q_centre_rad, np.zeros(7), Q_GOAL_RAD), 0.02,
                               collision=coll, clearance_m=lim.collision_margin_m, guard_margin_m=lim.guard_margin_m,
                               guard_lookahead_s=lim.guard_lookahead_s)
    rng = np.random.default_rng(5)
    within = np.full(len(coll.pair_names), 0.06)
    screened = 0
    for trial in range(40):
        q_ref = rng.uniform(ARM.q_min_rad, ARM.q_max_rad)
        problem._distance_ref.clear()
        problem.closest_distance(q_ref)
        problem._pair_distances(0, q_ref, within)  # the node's reference
        q = np.clip(q_ref + rng.normal(0.0, 0.05 if trial % 2 else 0.3, 7), ARM.q_min_rad, ARM.q_max_rad)
        problem.closest_distance(q)
        D = problem._pair_distances(0, q, within)
        full = coll.distances(q)
        read = np.isfinite(D)
        # the same narrow phase, whose GJK iterations start from the previous query's guess:
        # equal to its tolerance (measured: up to 2.3e-7 m; 1e-6 m, far below any bound: mm)
        np.testing.assert_allclose(D[read], full[read], rtol=0.0, atol=1e-6)
        assert np.all(full[~read] > within[~read])
        screened += int((~read).sum())
    assert screened > 0  # the premise: the bound left pairs out
