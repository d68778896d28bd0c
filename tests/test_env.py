"""The kinematic environment (sec:rl): determinism, transition, reward terms, specs."""

import numpy as np
import pytest

from arm.kinematics import constellation_distance
from policy_runtime.action import ActionSpec, action_to_command
from policy_runtime.observation import ObservationSpec, build_observation
from training.env import BatchedReachEnv, G1ReachEnv, ReachEnvConfig, RewardWeights
from training.targets import MIN_TARGET_NORM_M, TargetSet, sample_target_set


def test_determinism_under_seed():
    outs = []
    for _ in range(2):
        env = BatchedReachEnv(4, seed=7)
        obs = [env.reset()]
        rng = np.random.default_rng(0)
        for _ in range(20):
            obs.append(env.step(rng.uniform(-1, 1, (4, 7))).obs)
        outs.append(np.stack(obs))
    np.testing.assert_array_equal(outs[0], outs[1])
    other = BatchedReachEnv(4, seed=8)
    assert not np.array_equal(other.reset(), outs[0][0])


def test_target_sampling_and_initial_band(arm):
    ts = sample_target_set(arm, 500, seed=1)
    assert np.all(np.linalg.norm(ts.p_target_m, axis=1) > MIN_TARGET_NORM_M)
    assert np.all(ts.q_goal_rad >= arm.q_min_rad) and np.all(ts.q_goal_rad <= arm.q_max_rad)
    band = 0.15 * arm.q_range_rad
    assert np.all(np.abs(ts.q_init_rad - arm.q_centre_rad) <= band + 1e-12)
    p, R = arm.fk_batch(ts.q_goal_rad)
    np.testing.assert_allclose(p, ts.p_target_m)


def test_observation_layout(arm):
    env = BatchedReachEnv(3, seed=2)
    obs = env.reset()
    assert obs.shape == (3, 21) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:, :7], 2 * (env.q - arm.q_centre_rad) / arm.q_range_rad, rtol=1e-6)
    np.testing.assert_allclose(obs[:, 7:14], 0.0)
    np.testing.assert_allclose(obs[:, 14:17], (env.p_target - env.p) / 0.5, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(obs[:, 20], 1.0)
    env.step(np.zeros((3, 7)))
    np.testing.assert_allclose(env.observe()[:, 20], 1 - 1 / 300)


def test_transition_and_rnea_at_pre_update_state(arm):
    env = BatchedReachEnv(2, seed=3)
    env.reset()
    q0, dq0 = env.q.copy(), env.dq.copy()
    a = np.full((2, 7), 0.5)
    res = env.step(a)
    dq_step = 2.5 / 15.0
    np.testing.assert_allclose(env.q, np.clip(q0 + 0.5 * dq_step * 15 * 0.01, arm.q_min_rad, arm.q_max_rad))
    np.testing.assert_allclose(env.dq, (env.q - q0) / 0.01)
    ddq = (env.dq - dq0) / 0.01
    np.testing.assert_allclose(res.info["tau_nm"][0], arm.rnea(q0[0], dq0[0], ddq[0]), atol=1e-10)


def test_action_mapping_never_exceeds_speed_limit(arm, rng):
    spec = ActionSpec("incremental", arm.q_min_rad, arm.q_max_rad, 2.5, 15.0, 0.0, 0.01)
    assert spec.dq_step_max_rad == pytest.approx(0.16667, abs=1e-4)
    for _ in range(100):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        a = rng.uniform(-1, 1, 7)
        q_tgt, dq_cmd = action_to_command(spec, a, q, np.zeros(7))
        assert np.all(np.abs(dq_cmd) <= 2.5 + 1e-12)
        assert np.all(q_tgt >= arm.q_min_rad) and np.all(q_tgt <= arm.q_max_rad)


def test_reward_terms(arm):
    cfg = ReachEnvConfig()
    rw = cfg.reward
    env = BatchedReachEnv(1, cfg, seed=4)
    env.reset()
    d_prev = env.d_con.copy()
    res = env.step(np.full((1, 7), 0.3))
    t = res.info["reward_terms"]
    assert res.reward[0] == pytest.approx(sum(v[0] for v in t.values()))
    assert t["progress"][0] == pytest.approx(rw.delta_con * (d_prev[0] - env.d_con[0]))
    assert t["residual"][0] == pytest.approx(-rw.beta_res * np.linalg.norm(env.p_target[0] - env.p[0]))
    assert t["constellation"][0] == pytest.approx(np.exp(-rw.w_con * env.d_con[0]))
    assert t["step"][0] == -rw.c_step
    assert t["smooth"][0] == 0.0  # inactive at t = 0
    assert t["torque"][0] == pytest.approx(-rw.lambda_tau * np.sum(res.info["tau_nm"][0] ** 2))
    assert t["power"][0] == 0.0  # alpha = 0 in the paper
    assert t["success"][0] == 0.0
    dq_before = env.dq.copy()
    res = env.step(np.full((1, 7), -0.3))
    assert res.info["reward_terms"]["smooth"][0] == pytest.approx(-rw.lambda_smooth * np.sum((env.dq - dq_before) ** 2))


def test_success_bonus_and_termination(arm):
    env = BatchedReachEnv(1, seed=5)
    q_goal = np.array([0.2, 0.3, 0.1, 0.8, 0.0, 0.1, -0.1])
    p, R = arm.fk(q_goal)
    q_init = q_goal + 0.01  # ~1 cm, well inside the tolerance after one zero step
    env.reset(TargetSet(q_goal[None], p[None], R[None], q_init[None]))
    res = env.step(np.zeros((1, 7)))
    assert res.terminated[0] and not res.truncated[0]
    assert res.info["reward_terms"]["success"][0] == 700.0


def test_truncation_at_horizon():
    env = BatchedReachEnv(2, seed=6)
    env.reset()
    for k in range(300):
        res = env.step(np.zeros((2, 7)))
        if k < 299:
            assert not res.truncated.any()
    assert res.truncated.all()


def test_alpha_power_term():
    cfg = ReachEnvConfig(reward=RewardWeights(alpha_power_per_j=2.0))
    env = BatchedReachEnv(1, cfg, seed=4)
    env.reset()
    res = env.step(np.full((1, 7), 0.3))
    assert res.info["reward_terms"]["power"][0] == pytest.approx(-2.0 * res.info["power_w"][0] * 0.01)


@pytest.mark.parametrize("metric,standby_w", [("absolute", 0.0), ("battery", 12.5)])
def test_alpha_prices_the_chosen_energy_metric(metric, standby_w):
    """Same state and action: the absolute metric adds the power model's baseline, the
    battery metric the standby draw on top; net stays the paper's eq:power."""
    rewards = {}
    for m, s in (("net", 0.0), (metric, standby_w)):
        env = BatchedReachEnv(1, ReachEnvConfig(reward=RewardWeights(alpha_power_per_j=2.0, energy_metric=m,
                                                                     standby_power_w=s)), seed=4)
        env.reset()
        rewards[m] = env.step(np.full((1, 7), 0.3)).info["reward_terms"]["power"][0]
    baseline_w = env.power.baseline_w
    assert baseline_w > 3.0  # the paper's 3.30 W of copper loss at q = 0
    assert rewards[metric] - rewards["net"] == pytest.approx(-2.0 * (baseline_w + standby_w) * 0.01)


@pytest.mark.parametrize("kwargs", [{"energy_metric": "joules"}, {"standby_power_w": -1.0},
                                    {"standby_power_w": 5.0, "energy_metric": "absolute"}])
def test_reward_energy_metric_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError):
        RewardWeights(**kwargs)


def test_residual_attractor_with_ik_observation(arm):
    cfg = ReachEnvConfig(observation_layout="ik28", action_mode="residual_attractor")
    env = BatchedReachEnv(4, cfg, seed=9)
    obs = env.reset()
    assert obs.shape == (4, 28)
    assert np.all(env.ik_position_residual_m < 1e-3)
    p, _ = arm.fk_batch(env.q_ik)
    np.testing.assert_allclose(p, env.p_target, atol=1e-3)
    for _ in range(300):  # zero residual: the attractor alone converges
        res = env.step(np.zeros((4, 7)))
    assert np.all(np.linalg.norm(env.q - env.q_ik, axis=1) < 0.01)


def test_gymnasium_env_api():
    env = G1ReachEnv()
    obs, info = env.reset(seed=3)
    assert obs.shape == (21,) and env.observation_space.contains(obs.astype(np.float32))
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and "tau_nm" in info and info["tau_nm"].shape == (7,)
    assert set(info["power_terms_w"]) == {"mechanical", "copper", "coulomb", "viscous", "interaction"}


def test_bad_actions_are_refused():
    env = BatchedReachEnv(2, seed=1)
    env.reset()
    with pytest.raises(ValueError):
        env.step(np.zeros((3, 7)))
    with pytest.raises(ValueError):
        env.step(np.full((2, 7), np.nan))
