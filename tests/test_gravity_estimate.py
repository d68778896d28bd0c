"""The load estimate: fitted at a still start, fed forward along the reach, continuous at the start."""

import numpy as np
import pytest

from arm import load_arm_model
from arm.sampling import sample_initial_states
from policy_runtime.controllers import MinJerkController, ReachTarget
from policy_runtime.driver import SimulatedSession
from policy_runtime.energy import build_power_model
from policy_runtime.gravity_estimate import (GravityEstimateConfig, GravityEstimateError, GravityEstimator,
                                             THETA_MAX, THETA_MIN)
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.mujoco_backend import MujocoBackend
from sim_backend.plant import PlantSpec

ARM = load_arm_model()
Q_START = np.array([-0.2, 0.3, 0.0, 0.6, 0.0, 0.0, 0.0])
Q_GOAL = np.array([-0.6, 0.4, 0.1, 0.9, 0.2, 0.1, 0.0])
LOADED = PlantSpec(payload_kg=0.4, payload_com_m=(0.04, 0.0, 0.01), link_mass_scale=1.1)


def _load(rng) -> np.ndarray:
    """theta of issue 10's randomised plant: payload 0-0.5 kg within 5 cm, links +-15 %."""
    m = rng.uniform(0.0, 0.5)
    d = rng.normal(size=3)
    c = d / np.linalg.norm(d) * rng.uniform(0.0, 0.05)
    return np.r_[rng.uniform(-0.15, 0.15), m, m * c]


def test_the_fit_at_one_posture_predicts_the_load_at_another():
    """Over random loads and posture pairs, the gravity torque still missing at the goal is a
    small part of what carrying the start's holding torque there leaves (offline 0.17 vs 0.86
    N m mean; bar 0.4 x: a fixed seed, and linear algebra that agrees across CPUs to ~1e-12)."""
    est = GravityEstimator(ARM)
    rng = np.random.default_rng(3)
    missing_est, missing_carry = [], []
    for _ in range(200):
        theta = _load(rng)
        q_s, q_g = sample_initial_states(ARM, 2, rng)
        band = est.band_nm * rng.uniform(0.5, 3.0)
        z = ARM.gravity_error_regressor(q_s) @ theta + rng.uniform(-band, band)  # a hold in the stiction band
        residual = est.fit(q_s, z)
        truth = ARM.gravity_error_regressor(q_g) @ theta
        missing_est.append(np.linalg.norm(truth - est.torque_nm(q_g) - residual))
        missing_carry.append(np.linalg.norm(truth - z))
    assert np.mean(missing_est) < 0.4 * np.mean(missing_carry), (np.mean(missing_est), np.mean(missing_carry))


def test_bad_input_is_refused_and_changes_nothing():
    est = GravityEstimator(ARM)
    est.fit(Q_START, ARM.gravity_error_regressor(Q_START) @ np.r_[0.1, 0.3, 0.0, 0.0, 0.0])
    before = est.theta.copy()
    for q, z in ((Q_START, np.full(7, np.nan)), (Q_START, np.zeros(6)), (np.r_[Q_START[:6], np.inf], np.zeros(7))):
        with pytest.raises(GravityEstimateError):
            est.fit(q, z)
        np.testing.assert_array_equal(est.theta, before)
    assert est.fits == 1


def test_the_estimate_stays_in_its_box_and_the_rest_is_carried():
    est = GravityEstimator(ARM)
    z = np.full(7, 40.0)  # no load explains this
    residual = est.fit(Q_GOAL, z)
    assert np.all(est.theta >= THETA_MIN) and np.all(est.theta <= THETA_MAX)
    # what the bounded fit leaves beyond the stiction band is handed back whole
    r = z - est.torque_nm(Q_GOAL)
    np.testing.assert_allclose(np.abs(residual), np.abs(r) - est.band_nm, atol=1e-12)


def test_config_is_checked():
    with pytest.raises(ValueError):
        GravityEstimateConfig(prior_std=(0.1, 0.3, 0.01, 0.01))
    with pytest.raises(ValueError):
        GravityEstimateConfig(theta_min=(0.1, -0.5, -0.1, -0.1, -0.1))
    with pytest.raises(ValueError):
        GravityEstimateConfig(rest_speed_rad_s=0.0)


def _loop(plant: PlantSpec, enabled: bool = True) -> ControlLoop:
    be = MujocoBackend(plant=plant, q0_rad=Q_START)
    return ControlLoop(be, ARM, SafetyPipeline.for_arm(ARM), FaultLatch(), build_power_model(ARM),
                       LoopConfig(gravity_estimate=GravityEstimateConfig(enabled=enabled)), SimulatedClock())


def _held(plant: PlantSpec, enabled: bool = True, ticks: int = 250):
    loop = _loop(plant, enabled)
    session = SimulatedSession(loop)
    session.engage()
    state = None
    for state in session.hold(ticks):
        pass
    return loop, session, state


def test_a_still_start_refits_without_a_torque_step_beyond_the_stiction_band():
    loop, _, state = _held(LOADED)
    before = loop.tau_ff(state.q_rad) + loop.kp * (loop.q_hold_rad - state.q_rad)  # what holds the arm now
    used = loop.begin_reach(state)
    after = loop.tau_ff(state.q_rad)  # the reach's reference starts at the measured pose: no PD term
    assert used["refit"] and used["fits"] == 1
    assert np.all(np.abs(after - before) <= loop.gravity_estimator.band_nm + 1e-12), after - before
    # the load is found: 0.4 kg carried, links 10 % heavier (one posture, a prior: not exact)
    assert 0.2 < used["payload_kg"] < 0.7 and 0.0 < used["link_mass_error"] < 0.2, used
    # the arm's holding torque now comes from the estimate, the integral keeps only the rest
    assert np.max(np.abs(loop.integrator.tau_nm)) < 0.5 * np.max(np.abs(before - ARM.gravity_torque(state.q_rad)))


def test_a_moving_start_keeps_the_estimate():
    loop, _, state = _held(LOADED)
    loop.begin_reach(state)
    theta, tau_i = loop.gravity_estimator.theta.copy(), loop.integrator.tau_nm.copy()
    loop.integrator.dq_filtered_rad_s[:] = 0.5  # a preempt: the arm still swings
    used = loop.begin_reach(state)
    assert not used["refit"] and used["fits"] == 1
    np.testing.assert_array_equal(loop.gravity_estimator.theta, theta)
    np.testing.assert_array_equal(loop.integrator.tau_nm, tau_i)


def test_the_goal_meets_the_load_it_holds():
    """After a converged hold on a loaded MuJoCo plant, the feed-forward the loop will give at a
    goal where the load's moment differs misses the plant's gravity there by much less with the
    estimate than with the start's integral torque carried over (the loop before)."""
    import mujoco

    missing = {}
    for enabled in (False, True):
        loop, _, state = _held(LOADED, enabled)
        loop.begin_reach(state)
        be = loop.backend
        be.data.qpos[:7], be.data.qvel[:] = Q_GOAL, 0.0
        mujoco.mj_forward(be.model, be.data)
        bias = np.zeros(be.model.nv)
        mujoco.mj_rne(be.model, be.data, 0, bias)  # the plant's gravity torque at the goal
        missing[enabled] = float(np.linalg.norm(bias[:7] - loop.tau_ff(Q_GOAL)))
    assert missing[True] < 0.5 * missing[False], missing


def test_the_paper_loop_and_the_setting_turn_it_off():
    assert not LoopConfig.paper().gravity_estimate.enabled
    loop, _, state = _held(LOADED, enabled=False)
    assert loop.begin_reach(state) is None and not loop.gravity_estimator.active


@pytest.mark.parametrize("on", [True, False])
def test_the_service_setting_reaches_the_loop(tmp_path, on):
    pytest.importorskip("fastapi")
    from service.composition import compose
    from service.settings import load_settings

    settings = load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                             backend="kinematic", gravity_estimate=on)
    parts = compose(settings)
    try:
        assert parts.base_config.gravity_estimate.enabled is on and parts.loop.estimating_gravity is on
    finally:
        parts.store.close() if hasattr(parts.store, "close") else None


@pytest.mark.parametrize("enabled", [True, False])
def test_the_default_controller_feeds_the_plan_forward_on_the_arm_with_the_estimated_load(enabled):
    from arm.model import GRAVITY_ERROR_PARAMETERS
    from policy_runtime.controllers import MinEnergyController
    from policy_runtime.energy_plan.planner import MinEnergyPlanner

    loop, session, state = _held(LOADED, enabled)
    plan = MinEnergyPlanner(ARM, loop.power, library=None).plan(state.q_rad, state.dq_rad_s, Q_GOAL, 3.6)
    assert plan.trajectory is not None, plan.failure
    p, R = ARM.fk(Q_GOAL)
    ctl = MinEnergyController(float(ARM.dq_max_rad_s[0]), 0.01, ARM)
    out = session.reach(ctl, ReachTarget(p, R, Q_GOAL.copy(), energy_plan=plan.trajectory))
    assert out.status == "succeeded" and ctl.fallback is None, (out.reason, ctl.fallback)
    if not enabled:
        assert ctl.arm is ctl.nominal_arm and out.gravity_estimate is None
        return
    theta = np.array([out.gravity_estimate[k] for k in GRAVITY_ERROR_PARAMETERS])
    assert ctl.arm is not ctl.nominal_arm
    np.testing.assert_allclose(ctl.arm.gravity_torque(Q_GOAL),
                               ARM.gravity_torque(Q_GOAL) + ARM.gravity_error_regressor(Q_GOAL) @ theta, atol=1e-12)
    # the inertial torque it feeds forward is the loaded arm's: heavier than the model's
    dq, ddq = np.full(7, 0.5), np.full(7, 3.0)
    extra = (ctl.arm.rnea(Q_GOAL, dq, ddq) - ctl.arm.gravity_torque(Q_GOAL)) - \
        (ARM.rnea(Q_GOAL, dq, ddq) - ARM.gravity_torque(Q_GOAL))
    assert np.max(np.abs(extra)) > 0.05
