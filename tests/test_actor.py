"""Training companion -> export -> torch-only runtime: the contract between them."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from policy_runtime.actor import PolicyCardError, load_actor
from policy_runtime.selfcheck import U_FLOAT32, U_FLOAT64, compare, rounding_sigma
from hw_interface import JointState
from policy_runtime.controllers import PolicyController, ReachTarget, TickInput
from training.config import load_config
from training.env import BatchedReachEnv
from training.config import env_config_from_card
from training.export import export_run
from training.sac import train


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A few hundred SAC steps in CI, exported: the real pipeline at toy scale."""
    d = tmp_path_factory.mktemp("run")
    cfg = load_config(None, total_steps=600, learning_starts=200, eval_every_steps=400,
                      checkpoint_every_steps=400, eval_episodes=10, gradient_steps=1, batch_size=64)
    state = train(cfg, d / "run", seed=3)
    assert state.steps >= 600
    out = d / "models" / "tiny.pt"
    card = export_run(d / "run", out, eval_episodes=10, eval_seed=99)
    return d / "run", out, card


def test_training_writes_checkpoints_logs_and_resumes(exported):
    run, _, _ = exported
    for rel in ("config.json", "state.json", "progress.csv", "checkpoints/last.zip",
                "checkpoints/last_replay_buffer.pkl", "best/model.zip"):
        assert (run / rel).exists(), rel
    cfg = load_config(None, total_steps=800, learning_starts=200, eval_every_steps=400,
                      checkpoint_every_steps=400, eval_episodes=10, gradient_steps=1, batch_size=64)
    state = train(cfg, run, resume=True)
    assert state.steps >= 800
    from stable_baselines3 import SAC

    m = SAC.load(run / "checkpoints" / "last.zip")
    m.load_replay_buffer(run / "checkpoints" / "last_replay_buffer.pkl")
    assert m.replay_buffer.size() * m.replay_buffer.n_envs >= 800  # the buffer came back with the run


def test_sigterm_mid_run_checkpoints_where_it_stopped_and_resumes(tmp_path, monkeypatch):
    """A run killed politely (SIGTERM, as a session's end or an operator sends) between two
    periodic checkpoints saves model and buffer on its way out; the resume continues from there."""
    import os
    import signal

    from stable_baselines3 import SAC

    import training.sac as sac

    cfg = load_config(None, total_steps=2000, learning_starts=100, eval_every_steps=10_000,
                      checkpoint_every_steps=10_000, eval_episodes=4, gradient_steps=1, batch_size=32)
    original = sac.TrainCallback._on_step
    sent = []

    def on_step(self):
        if self.model.num_timesteps >= 400 and not sent:
            sent.append(self.model.num_timesteps)
            os.kill(os.getpid(), signal.SIGTERM)
        return original(self)

    monkeypatch.setattr(sac.TrainCallback, "_on_step", on_step)
    before = signal.getsignal(signal.SIGTERM)
    state = train(cfg, tmp_path / "run", seed=4)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the caller's again
    assert sent and state.steps == sent[0] < 2000  # stopped at the signal, not at the budget
    m = SAC.load(tmp_path / "run" / "checkpoints" / "last.zip")
    assert m.num_timesteps == state.steps
    monkeypatch.setattr(sac.TrainCallback, "_on_step", original)
    with pytest.raises(ValueError, match="not shrink"):  # a resume never cuts the run's budget
        train(replace(cfg, total_steps=1000), tmp_path / "run", resume=True)
    state = train(None, tmp_path / "run", resume=True)  # None: the budget the run was started with
    assert state.steps >= 2000


def test_exported_actor_reproduces_sb3_actions(exported):
    run, out, card = exported
    from stable_baselines3 import SAC

    model = SAC.load(run / "best" / "model.zip")
    actor = load_actor(out)
    obs = np.random.default_rng(1).normal(size=(100, actor.obs_spec.dim)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)  # SB3: float32
    # float32 against the float64 function: the tolerance of float32 rounding (selfcheck's model)
    check = compare("sb3", expected, actor.act(obs), rounding_sigma(actor.layers, obs, U_FLOAT32), U_FLOAT32, "", "")
    assert check.passed, check
    assert check.max_abs_diff > 0 or np.all(expected == actor.act(obs))
    # one observation alone and in a batch: one float64 function (BLAS may sum in another order)
    one = compare("single", actor.act(obs[:1]), actor.act(obs)[:1], rounding_sigma(actor.layers, obs[:1], U_FLOAT64),
                  U_FLOAT64, "", "")
    assert one.passed and actor.act(obs[0]).shape == (7,)


def test_an_artifact_already_there_is_not_overwritten(exported, capsys):
    from cli.main import main as cli_main

    run, out, _ = exported
    before = {p: p.read_bytes() for p in (out, out.with_suffix(".npz"), out.with_suffix(".json"))}
    with pytest.raises(FileExistsError, match="not overwritten"):
        export_run(run, out, eval_episodes=0)
    assert cli_main(["export", str(run), "--out", str(out), "--eval-episodes", "0"]) == 2
    assert "--force" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in before} == before
    # --force: the same run, the same weights (and the fixture's evaluation, for the tests after this one)
    card = export_run(run, out, eval_episodes=10, eval_seed=99, overwrite=True)
    assert card["weights_sha256"] == json.loads(before[out.with_suffix(".json")])["weights_sha256"]


def test_a_last_checkpoints_card_does_not_claim_the_selection(exported, tmp_path):
    run, _, card = exported
    assert card["training"]["checkpoint"] == "best" and "success_rate" in card["training"]["selection"]
    last = export_run(run, tmp_path / "last.pt", checkpoint="last", eval_episodes=0)
    sel = last["training"]["selection"]
    assert "not the held-out selection" in sel["criterion"] and "success_rate" not in sel
    assert sel["best_held_out"]["steps"] == json.loads((run / "best" / "eval.json").read_text())["steps"]


def test_card_contents(exported):
    _, out, card = exported
    for key in ("observation", "action", "joint_order", "limits", "training", "evaluation", "weights_sha256",
                "weights_npz", "self_check"):
        assert key in card
    assert card["action"]["dq_step_max_rad"] == pytest.approx(2.5 / 15.0)
    assert card["training"]["config"]["learning_rate"] == 3e-4
    assert card["evaluation"]["episodes"] == 10 and card["evaluation"]["seed"] == 99


def _mutated(out, tmp_path, mutate):
    pt = tmp_path / "m.pt"
    shutil.copy(out, pt)
    shutil.copy(out.with_suffix(".npz"), pt.with_suffix(".npz"))
    card = json.loads(out.with_suffix(".json").read_text())
    mutate(card)
    pt.with_suffix(".json").write_text(json.dumps(card))
    return pt


@pytest.mark.parametrize("field,mutate", [
    ("limits.q_min_rad", lambda c: c["limits"]["q_min_rad"].__setitem__(0, -3.0)),
    ("joint_order", lambda c: c["joint_order"].reverse()),
    ("weights_sha256", lambda c: c.__setitem__("weights_sha256", "0" * 64)),
    ("weights_npz.sha256", lambda c: c["weights_npz"].__setitem__("sha256", "0" * 64)),
    ("weights_npz", lambda c: c.pop("weights_npz")),
    ("action.dq_step_max_rad", lambda c: c["action"].__setitem__("kp_per_s", 10.0)),
    ("observation.q_range_rad", lambda c: c["observation"]["q_range_rad"].__setitem__(2, 1.0)),
])
def test_card_check_rejects_a_mismatch(exported, tmp_path, field, mutate):
    _, out, _ = exported
    with pytest.raises(PolicyCardError) as exc:
        load_actor(_mutated(out, tmp_path, mutate))
    assert exc.value.field == field


def test_runtime_observation_is_the_environments(exported, arm):
    """The loop's PolicyController builds exactly the env's observation (one implementation)."""
    _, out, _ = exported
    actor = load_actor(out)
    env = BatchedReachEnv(1, env_config_from_card(actor.card), seed=5)
    obs_env = env.reset()
    ctrl = PolicyController(actor)
    ctrl.start(None, ReachTarget(env.p_target[0], env.R_target[0], env.q_ik[0]))
    for k in range(20):
        p, R = arm.fk(env.q[0])
        from arm.kinematics import orientation_error

        tick = TickInput(env.q[0].copy(), env.dq[0].copy(), p, R, orientation_error(env.R_target[0], R), k)
        out_rt = ctrl.act(tick)
        np.testing.assert_allclose(out_rt.observation, obs_env[0], atol=1e-6)
        obs_env = env.step(actor.act(obs_env)).obs


def test_the_ticks_single_observation_equals_the_batched_one():
    """``observation_single`` (the control tick's) is ``build_observation`` for one state,
    bit for bit, on both layouts."""
    import numpy as np

    from policy_runtime.observation import ObservationSpec, build_observation, observation_single

    rng = np.random.default_rng(5)
    for layout in ("paper21", "ik28"):
        spec = ObservationSpec(layout, rng.normal(size=7), rng.uniform(1, 3, 7), 2.5, 0.5, 300)
        for k in (0, 17, 300):
            q, dq, qik = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7)
            p, pt, e = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
            single = observation_single(spec, q, dq, p, pt, e, k, qik)
            batched = build_observation(spec, q[None], dq[None], p[None], np.eye(3)[None], pt[None], np.eye(3)[None],
                                        np.array([k]), qik[None], e[None])[0]
            np.testing.assert_array_equal(single, batched)


def test_learning_curves_draw_runs_side_by_side_and_refuse_bad_files(tmp_path):
    from training.curves import ProgressFileError, plot_learning_curves, read_progress

    head = "steps,wall_clock_s,success_rate,energy_success_j,energy_all_j\n"
    a = tmp_path / "a.csv"
    a.write_text(head + "200000,300,0.1,80.0,90\n100000,120,0.0,inf,70\n")
    b = tmp_path / "b.csv"
    b.write_text(head + "100000,400,0.3,60.0,65\n")
    d = read_progress(a)
    np.testing.assert_array_equal(d["steps"], [100000, 200000])  # sorted by steps
    assert np.isinf(d["energy_success_j"][0])
    png = plot_learning_curves([("gs1", a), ("gs4", b)], tmp_path / "fig" / "curves.png")
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    bad = tmp_path / "bad.csv"
    bad.write_text("steps,success_rate\n1,0.5\n")
    with pytest.raises(ProgressFileError, match="missing columns"):
        read_progress(bad)
    (tmp_path / "empty.csv").write_text(head)
    with pytest.raises(ProgressFileError, match="no evaluation rows"):
        read_progress(tmp_path / "empty.csv")
    with pytest.raises(FileNotFoundError):
        read_progress(tmp_path / "missing.csv")


def test_distillation_dataset_is_the_teachers_episodes_and_fitting_reduces_the_loss():
    """Every row is a step of a teacher episode up to its first entry, labelled with that
    episode's constant action; behaviour cloning moves the student towards the labels."""
    from training.distill import LABEL_CLIP, fit, teacher_dataset
    from training.targets import sample_target_set
    from policy_runtime.torch_actor import MLPActor

    from arm import load_arm_model

    arm = load_arm_model()
    shipped = load_actor(None, arm)
    cfg = env_config_from_card(shipped.card)
    ts = sample_target_set(arm, 3, 11)
    actions = np.array([[-1.0] * 7, [0.0] * 7, [0.5] * 7])
    x, y = teacher_dataset(ts, cfg, actions, arm)
    env = BatchedReachEnv(3, cfg, seed=0, arm=arm)
    env.reset(ts)
    steps = np.zeros(3, int)
    done = np.zeros(3, bool)
    for _ in range(300):
        steps[~done] += 1
        done |= env.step(actions).terminated
        if done.all():
            break
    assert done.all() and len(x) == steps.sum() == len(y)
    assert x.shape[1] == shipped.obs_spec.dim
    np.testing.assert_allclose(np.unique(y, axis=0), np.clip(np.unique(actions, axis=0), -LABEL_CLIP, LABEL_CLIP), atol=1e-6)
    import torch

    torch.manual_seed(0)  # the student's initial weights, independent of the tests before
    net = MLPActor(shipped.obs_spec.dim, [32, 32])
    losses = fit(net, x, y, epochs=60, lr=3e-3, seed=0)
    assert losses[-1] < 0.2 * losses[0]
