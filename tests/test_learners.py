"""The SAC learner option (issue 29): ``learner = "sb3" | "sbx"`` builds, trains, checkpoints
and resumes with its replay buffer; SBX (optional, the ``train`` extra) is skipped where absent."""

import json

import numpy as np
import pytest

from tests.learner_helpers import needs_sbx
from training.config import SACConfig, config_from_dict, load_config
from training.learners import SBX_MISSING, sac_class, sbx_available


def test_learner_is_validated_and_defaults_to_sb3():
    assert SACConfig().learner == "sb3"
    assert load_config("configs/paper21_gs4.toml").learner == "sb3"
    with pytest.raises(ValueError, match="learner"):
        SACConfig(learner="torchrl")
    d = SACConfig().to_dict()
    d.pop("learner")  # a run saved before the option resumes as SB3
    assert config_from_dict(d).learner == "sb3"


@pytest.mark.skipif(sbx_available(), reason="sbx-rl is installed: the missing-library message is not reachable")
def test_missing_sbx_says_how_to_install():
    with pytest.raises(ImportError, match="sbx-rl") as exc:
        sac_class("sbx")
    assert str(exc.value) == SBX_MISSING


@needs_sbx
def test_sbx_trains_checkpoints_and_resumes_with_its_buffer(tmp_path):
    from training.learners import load_sac
    from training.sac import train
    from training.vec_env import ReachVecEnv

    kw = dict(learner="sbx", learning_starts=64, eval_every_steps=160, checkpoint_every_steps=160,
              eval_episodes=4, batch_size=32, buffer_size=2000, net_arch=(32, 32))
    state = train(load_config("configs/paper21_gs4.toml", total_steps=160, **kw), tmp_path / "run", seed=2)
    assert state.steps >= 160
    ck = tmp_path / "run" / "checkpoints"
    for rel in ("last.zip", "last_replay_buffer.pkl"):
        assert (ck / rel).exists(), rel
    assert (tmp_path / "run" / "best" / "model.zip").exists()
    from training.export import export_run

    card = export_run(tmp_path / "run", tmp_path / "sbx_tiny.pt", eval_episodes=0)  # raises on a mismatch
    assert card["training"]["algorithm"] == "SAC (sbx-rl, JAX)" and card["training"]["config"]["learner"] == "sbx"
    cfg = load_config("configs/paper21_gs4.toml", total_steps=240, **kw)
    env = ReachVecEnv(cfg.n_envs, cfg.env, seed=0)
    before = load_sac("sbx", ck / "last.zip", env)
    obs = env.reset()
    a_before, _ = before.predict(obs, deterministic=True)
    state = train(cfg, tmp_path / "run", resume=True)
    assert state.steps >= 240
    after = load_sac("sbx", ck / "last.zip", env)
    after.load_replay_buffer(ck / "last_replay_buffer.pkl")
    assert after.num_timesteps == state.steps
    assert after.replay_buffer.size() * after.replay_buffer.n_envs >= 240  # the buffer came back and grew
    a_after, _ = after.predict(obs, deterministic=True)
    assert not np.allclose(a_before, a_after)  # the resumed run kept learning


def test_a_run_writes_its_status_as_strict_json(tmp_path, monkeypatch):
    """status.json: steps, rate, ETA and the last held-out evaluation, no NaN/Infinity tokens."""
    import json

    import training.sac as sac

    monkeypatch.setattr(sac, "STATUS_EVERY_S", 0.0)
    cfg = load_config(None, total_steps=160, learning_starts=64, eval_every_steps=80, checkpoint_every_steps=10_000,
                      eval_episodes=2, gradient_steps=1, batch_size=16, net_arch=(16, 16))
    sac.train(cfg, tmp_path / "run", seed=1)
    text = (tmp_path / "run" / "status.json").read_text()
    status = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c} in status.json"))
    assert status["learner"] == "sb3" and status["total_steps"] == 160 and 0 < status["steps"] <= 160
    assert status["steps_per_s"] > 0 and status["eta_s"] is not None
    assert status["last_eval"]["steps"] in (80, 160)
    if status["last_eval"]["success_rate"] == 0:  # no success: no energy on successes (null, not Infinity)
        assert status["last_eval"]["energy_success_j"] is None


def test_sbx_refuses_the_torch_only_actor_options():
    from training.learners import build_sac

    cfg = load_config(None, learner="sbx", zero_init_actor_mean=True)
    with pytest.raises(ValueError, match="sbx"):
        build_sac(cfg, env=None, seed=0)


def test_the_temperature_is_auto_or_a_positive_number_and_reaches_the_learner_as_it_takes_it():
    assert SACConfig().ent_coef_value() == "auto"
    assert SACConfig(ent_coef="auto_0.5").ent_coef_value() == "auto_0.5"
    assert load_config("configs/paper21_gs4_ent0.02.toml").ent_coef_value() == 0.02
    assert SACConfig(ent_coef="0.05").ent_coef_value() == 0.05  # a string from an older card or CLI
    for bad in ("automatic", "auto_x", "auto_0", "-0.1", 0.0, "nan", float("inf"), True):
        with pytest.raises(ValueError, match="ent_coef"):
            SACConfig(ent_coef=bad)
    cfg = load_config("configs/paper21_gs4_ent0.02.toml")
    assert {k: v for k, v in cfg.to_dict().items() if k != "ent_coef"} == \
        {k: v for k, v in load_config("configs/paper21_gs4.toml").to_dict().items() if k != "ent_coef"}


def test_a_fixed_temperature_builds_an_sb3_sac_with_it():
    from training.learners import build_sac
    from training.vec_env import ReachVecEnv

    cfg = load_config("configs/paper21_gs4_ent0.02.toml", net_arch=(16, 16), n_envs=1, buffer_size=100)
    model = build_sac(cfg, ReachVecEnv(1, cfg.env, seed=0), seed=0)
    assert model.ent_coef_optimizer is None and float(model.ent_coef_tensor) == pytest.approx(0.02)


@needs_sbx
def test_a_fixed_temperature_builds_an_sbx_sac_with_it():
    from training.learners import build_sac
    from training.vec_env import ReachVecEnv

    cfg = load_config("configs/paper21_gs4_ent0.02.toml", learner="sbx", net_arch=(16, 16), n_envs=1, buffer_size=100)
    model = build_sac(cfg, ReachVecEnv(1, cfg.env, seed=0), seed=0)
    assert type(model.ent_coef).__name__ == "ConstantEntropyCoef"
    assert float(model.ent_coef.apply({"params": model.ent_coef_state.params})) == pytest.approx(0.02)


def test_a_resume_keeps_its_config_and_seed_and_never_shrinks_its_budget(tmp_path, capsys):
    from cli.main import main as cli_main

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"seed": 3, "config": SACConfig(total_steps=1000).to_dict()}))
    for extra in (["--config", "configs/paper21_gs4.toml"], ["--seed", "4"], ["--learner", "sbx"]):
        assert cli_main(["train", "--resume", str(run), *extra]) == 2
        assert "keeps the config, learner and seed" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(run), "--steps", "500"]) == 2
    assert "not shrink it to 500" in capsys.readouterr().err
    assert not (run / "checkpoints").exists()  # nothing trained
