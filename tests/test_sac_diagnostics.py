"""training.sac_diagnostics (issue 29): a SAC checkpoint's deterministic and stochastic actor
as numpy, the same functions as the learner's own; the failure breakdown partitions the
failures."""

import json

import numpy as np
import pytest

from policy_runtime.selfcheck import U_FLOAT32, compare, rounding_sigma
from training.config import load_config
from tests.learner_helpers import needs_sbx
from training.learners import build_sac
from training.sac_diagnostics import (NEAR_MISS_TOLERANCES, diagnose, failure_breakdown, gaussian_actor,
                                      main, success_by_travel)
from training.vec_env import ReachVecEnv

SMALL = dict(net_arch=(32, 32), n_envs=2, learning_starts=16, batch_size=16, buffer_size=500)


def _model(learner: str, tmp_path=None):
    cfg = load_config("configs/paper21_gs4.toml", learner=learner, **SMALL)
    env = ReachVecEnv(cfg.n_envs, cfg.env, seed=3)
    model = build_sac(cfg, env, seed=3)
    model.learn(48)  # a few updates: weights and the log-std head away from their initial values
    if tmp_path is not None:
        run = tmp_path / "run"
        (run / "checkpoints").mkdir(parents=True)
        model.save(run / "checkpoints" / "last.zip")
        (run / "config.json").write_text(json.dumps({"seed": 3, "config": cfg.to_dict()}))
        return model, run
    return model


def _obs(n: int = 64) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, 21)).astype(np.float32)


def _check(name, a, b, layers, obs, squash=True):
    """a (the learner's float32) against b (our float64) within float32's rounding of the
    network (policy_runtime.selfcheck's model; ``squash=False``: a linear head's output)."""
    res = compare(name, a, b, rounding_sigma(layers, obs, U_FLOAT32, squash=squash), U_FLOAT32, name, "")
    assert res.passed, res


def _layers(actor, head):
    """The (out, in) layers of rounding_sigma's model: the hidden layers, then ``head``."""
    return [(w.T, b) for w, b in actor.hidden] + [(head[0].T, head[1])]


def test_sb3_deterministic_actor_and_gaussian_match_the_learners_own():
    import torch

    model = _model("sb3")
    actor = gaussian_actor(model, "sb3")
    obs = _obs()
    a_sb3, _ = model.predict(obs, deterministic=True)  # float32: compared within its rounding
    _check("deterministic", a_sb3, actor.act(obs), _layers(actor, actor.mu), obs)
    with torch.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(torch.as_tensor(obs))
    _check("log_std", log_std.numpy(), actor.log_std(obs), _layers(actor, actor.log_std_head), obs, squash=False)
    _check("mean", mean.numpy(), actor.mean(obs), _layers(actor, actor.mu), obs, squash=False)


def test_the_stochastic_actor_samples_the_gaussian_before_its_tanh():
    model = _model("sb3")
    actor = gaussian_actor(model, "sb3")
    obs = np.repeat(_obs(1), 20_000, axis=0)
    u = np.arctanh(np.clip(actor.with_rng(np.random.default_rng(1)).act(obs), -1 + 1e-12, 1 - 1e-12))
    mu, std = actor.mean(obs[:1])[0], np.exp(actor.log_std(obs[:1])[0])
    n = len(obs)
    # 5 standard errors of a mean (std / sqrt n) and of a standard deviation (std / sqrt(2 n))
    assert np.all(np.abs(u.mean(axis=0) - mu) < 5 * std / np.sqrt(n))
    assert np.all(np.abs(u.std(axis=0) - std) < 5 * std / np.sqrt(2 * n))
    # the same generator seed draws the same actions
    a1 = actor.with_rng(np.random.default_rng(7)).act(obs[:8])
    a2 = actor.with_rng(np.random.default_rng(7)).act(obs[:8])
    assert np.array_equal(a1, a2) and not np.array_equal(a1, actor.act(obs[:8]))


@needs_sbx
def test_sbx_deterministic_actor_and_gaussian_match_the_learners_own():
    model = _model("sbx")
    actor = gaussian_actor(model, "sbx")
    obs = _obs()
    a, _ = model.predict(obs, deterministic=True)
    _check("sbx deterministic", a, actor.act(obs), _layers(actor, actor.mu), obs)
    dist = model.policy.actor_state.apply_fn(model.policy.actor_state.params, obs).distribution  # before the tanh
    _check("sbx mean", np.asarray(dist.mean()), actor.mean(obs), _layers(actor, actor.mu), obs, squash=False)
    _check("sbx log_std", np.log(np.asarray(dist.stddev())), actor.log_std(obs), _layers(actor, actor.log_std_head),
           obs, squash=False)


def test_failure_breakdown_partitions_the_failures():
    success = np.array([True, False, False, False, False, False])
    pos = np.array([0.01, 0.05, 0.01, 0.10, 0.045, 0.30])
    ori = np.array([0.05, 0.10, 0.30, 0.50, 0.17, 0.10])
    closest = np.array([0.5, 1.3, 2.0, 3.0, 1.2, 1.0 + 0.999 * (NEAR_MISS_TOLERANCES - 1)])
    f = failure_breakdown(success, pos, ori, closest, 0.04, 0.15)
    assert f["failures"] == 5
    assert (f["position_only"], f["orientation_only"], f["both"], f["neither"]) == (2, 1, 2, 0)
    assert f["position_only"] + f["orientation_only"] + f["both"] + f["neither"] == f["failures"]
    assert f["near_miss"] == 2  # the 1.2 and the one just inside 1.25, not the success's 0.5


def test_success_by_travel_counts_every_episode_once():
    travel = np.array([0.1, 0.25, 0.25, 0.45, 0.65, 0.7])
    rows = success_by_travel(np.array([1, 0, 1, 1, 0, 0], bool), travel)
    assert sum(r["n"] for r in rows) == 6
    assert rows[1]["n"] == 2 and rows[1]["success_rate"] == 0.5
    assert [r["success_rate"] for r in rows if r["n"] == 0] == [None] * sum(r["n"] == 0 for r in rows)


def test_diagnose_a_checkpoint_and_the_cli_refuses_to_overwrite(tmp_path, capsys):
    from training.evaluation import ActorBatchController, run_kinematic_episodes
    from training.sac import SB3ActorAdapter
    from training.targets import sample_target_set

    model, run = _model("sb3", tmp_path)
    d = diagnose(run, "last", episodes=6, seed=11, samples=1, progress=False)
    # the deterministic evaluation is training's own held-out evaluation of that model (SB3's
    # float32 actions): the same episodes' final errors. Tolerance: float32 rounds an action
    # by ~6e-8 of Delta q_max = 0.17 rad; 300 steps of it move the hand by < 1e-5 m and turn it
    # by < 1e-5 rad, 1e-4 leaves 10x room for the dynamics' amplification
    cfg = load_config("configs/paper21_gs4.toml", learner="sb3", **SMALL)
    from arm import load_arm_model

    arm = load_arm_model()
    m, stats = run_kinematic_episodes(ActorBatchController(SB3ActorAdapter(model)), sample_target_set(arm, 6, 11),
                                      cfg.env, arm, False, 11)
    assert d["deterministic"]["success_rate"] == m["success_rate"]
    f = d["deterministic"]["failure"]
    assert f["failures"] == int((~stats.success).sum())
    fail = ~stats.success
    assert f["final_position_error_m_median"] == pytest.approx(float(np.median(stats.final_pos_m[fail])), abs=1e-4)
    assert f["final_orientation_error_rad_median"] == pytest.approx(float(np.median(stats.final_ori_rad[fail])),
                                                                    abs=1e-4)
    assert len(d["stochastic"]) == 1 and 0.0 <= d["stochastic"][0]["success_rate"] <= 1.0
    out = tmp_path / "d.json"
    assert main([str(run), "--episodes", "4", "--samples", "0", "--out", str(out)]) == 0
    before = out.read_text()
    assert main([str(run), "--episodes", "4", "--samples", "0", "--out", str(out)]) == 2
    assert out.read_text() == before and "exists" in capsys.readouterr().err
    assert main([str(run), "--checkpoint", "best", "--out", str(tmp_path / "e.json")]) == 2
    assert not (tmp_path / "e.json").exists()
