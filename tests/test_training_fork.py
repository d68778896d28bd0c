"""A run continued from another's checkpoint under a fixed temperature (issue 29's entropy
ablation at the plateau): ``train(init_from=...)`` / ``g1reach train --init-from``; the
temperature holds through updates, a save and a resume; nothing else may differ."""

import hashlib
import json

import pytest

from tests.learner_helpers import needs_sbx
from training.config import load_config
from training.learners import load_sac, set_fixed_temperature, temperature

TINY = dict(learning_starts=32, eval_every_steps=64, checkpoint_every_steps=64, eval_episodes=3, batch_size=16,
            buffer_size=1000, net_arch=(16, 16), n_envs=2)


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A finished 64-step SB3 run of the paper's config (auto temperature), shrunk."""
    from training.sac import train

    run = tmp_path_factory.mktemp("fork") / "source"
    train(load_config("configs/paper21_gs4.toml", total_steps=64, **TINY), run, seed=1)
    return run


def _learn_keeps_the_temperature(learner: str, tmp_path):
    from training.learners import build_sac
    from training.vec_env import ReachVecEnv

    cfg = load_config("configs/paper21_gs4.toml", learner=learner, **TINY)
    env = ReachVecEnv(cfg.n_envs, cfg.env, seed=0)
    model = build_sac(cfg, env, seed=0)
    model.learn(48)  # auto: the temperature moves away from its initial 1.0
    assert temperature(model, learner) != pytest.approx(1.0, abs=1e-6)
    set_fixed_temperature(model, learner, 0.03)
    model.learn(48, reset_num_timesteps=False)  # updates: an auto temperature would move
    assert temperature(model, learner) == pytest.approx(0.03, rel=1e-6)
    model.save(tmp_path / "m.zip")
    loaded = load_sac(learner, tmp_path / "m.zip", env)
    assert temperature(loaded, learner) == pytest.approx(0.03, rel=1e-6)
    loaded.learn(32, reset_num_timesteps=False)
    assert temperature(loaded, learner) == pytest.approx(0.03, rel=1e-6)


def test_sb3_a_fixed_temperature_holds_through_updates_save_and_load(tmp_path):
    _learn_keeps_the_temperature("sb3", tmp_path)


@needs_sbx
def test_sbx_a_fixed_temperature_holds_through_updates_save_and_load(tmp_path):
    _learn_keeps_the_temperature("sbx", tmp_path)


@pytest.mark.parametrize("alpha", [0.0, -0.1, float("nan"), float("inf"), True, "0.02"])
def test_a_fixed_temperature_is_a_positive_number(alpha):
    with pytest.raises(ValueError, match="fixed temperature"):
        set_fixed_temperature(object(), "sb3", alpha)


def test_a_run_from_anothers_checkpoint_continues_its_steps_under_the_new_temperature(source, tmp_path):
    _fork_and_resume("sb3", source, tmp_path)


@needs_sbx
def test_sbx_a_run_from_anothers_checkpoint_continues_under_the_new_temperature(tmp_path):
    from training.sac import train

    src = tmp_path / "source"
    train(load_config("configs/paper21_gs4.toml", total_steps=64, learner="sbx", **TINY), src, seed=1)
    _fork_and_resume("sbx", src, tmp_path)


def _fork_and_resume(learner: str, source, tmp_path):
    from training.sac import train

    before = {p.name: _sha(p) for p in (source / "checkpoints").iterdir()}
    cfg = load_config("configs/paper21_gs4_ent0.02.toml", total_steps=128, learner=learner, **TINY)
    fork = tmp_path / "fork"
    state = train(cfg, fork, seed=5, init_from=source)
    saved = json.loads((fork / "config.json").read_text())
    assert saved["init_from"]["run"] == str(source) and saved["init_from"]["steps"] == 64
    assert saved["init_from"]["last_sha256"] == before["last.zip"]
    assert saved["config"]["ent_coef"] == 0.02 and state.steps >= 128
    model = load_sac(learner, fork / "checkpoints" / "last.zip", None)
    assert model.num_timesteps >= 128 and temperature(model, learner) == pytest.approx(0.02)
    model.load_replay_buffer(fork / "checkpoints" / "last_replay_buffer.pkl")
    assert model.replay_buffer.size() * model.replay_buffer.n_envs >= 128  # the source's buffer, grown
    with open(fork / "progress.csv") as f:
        assert int(float(f.readlines()[1].split(",")[0])) == 128  # its evaluations count on from 64
    assert {p.name: _sha(p) for p in (source / "checkpoints").iterdir()} == before  # the source is untouched
    # resumed like any run: it keeps its source's record and its temperature
    state = train(load_config(None, total_steps=192), fork, resume=True)
    assert json.loads((fork / "config.json").read_text())["init_from"] == saved["init_from"]
    model = load_sac(learner, fork / "checkpoints" / "last.zip", None)
    assert model.num_timesteps >= 192 and temperature(model, learner) == pytest.approx(0.02)


def test_a_run_from_anothers_checkpoint_may_change_only_the_temperature_and_budget(source, tmp_path, capsys):
    from cli.main import main as cli_main
    from training.sac import train

    cases = [
        (load_config("configs/paper21_gs4_ent0.02.toml", total_steps=128, **{**TINY, "gamma": 0.95}), "gamma"),
        (load_config("configs/paper21_gs4.toml", total_steps=128, **TINY), "fixed temperature"),
        (load_config("configs/paper21_gs4_ent0.02.toml", total_steps=64, **TINY), "leaves nothing"),
    ]
    for k, (cfg, why) in enumerate(cases):
        with pytest.raises(ValueError, match=why):
            train(cfg, tmp_path / f"f{k}", init_from=source)
        assert not (tmp_path / f"f{k}").exists()  # refused before anything is written
    with pytest.raises(ValueError, match="no run with a checkpoint"):
        train(cases[0][0], tmp_path / "g", init_from=tmp_path)
    partial = tmp_path / "partial"  # a run without its state.json: its steps are not known
    (partial / "checkpoints").mkdir(parents=True)
    for name in ("config.json",):
        (partial / name).write_text((source / name).read_text())
    for name in ("last.zip", "last_replay_buffer.pkl"):
        (partial / "checkpoints" / name).write_bytes((source / "checkpoints" / name).read_bytes())
    with pytest.raises(ValueError, match="state.json"):
        train(cases[0][0], tmp_path / "g", init_from=partial)
    # its state.json behind its checkpoint (a source still writing): refused at the load
    (partial / "state.json").write_text(json.dumps({**json.loads((source / "state.json").read_text()), "steps": 32}))
    ok = load_config("configs/paper21_gs4_ent0.02.toml", total_steps=128, **TINY)
    with pytest.raises(ValueError, match="still training"):
        train(ok, tmp_path / "g2", init_from=partial)
    with pytest.raises(ValueError, match="new run"):
        train(cases[0][0], source, resume=True, init_from=source)
    assert cli_main(["train", "--resume", str(source), "--init-from", str(source)]) == 2
    assert "--init-from" in capsys.readouterr().err
    assert cli_main(["train", "--config", "configs/paper21_gs4.toml", "--steps", "128", "--init-from", str(source),
                     "--out", str(tmp_path / "h")]) == 2  # not the shrunk source's config: refused, clearly
    assert "may change only" in capsys.readouterr().err and not (tmp_path / "h").exists()
