"""analysis.checkpoint_sweep (issue 29): every checkpoint of a run on one target set, resumed
where it stopped, beside training's logged reward; refuses the report seed and a file made
for another sweep."""

import csv
import json
import math

import numpy as np
import pytest

from analysis import checkpoint_sweep as cs
from analysis.checkpoint_sweep import REPORT_SEED, SweepError, SweepRow, checkpoints, selections, sweep, value_at
from training.config import load_config
from training.learners import build_sac
from training.vec_env import ReachVecEnv

SMALL = dict(net_arch=(32, 32), n_envs=2, learning_starts=16, batch_size=16, buffer_size=500)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny SB3 run with checkpoints at 16, 48 and 64 steps (and a non-checkpoint file),
    and TensorBoard scalars of the training rollouts."""
    from torch.utils.tensorboard import SummaryWriter

    cfg = load_config("configs/paper21_gs4.toml", learner="sb3", **SMALL)
    env = ReachVecEnv(cfg.n_envs, cfg.env, seed=3)
    model = build_sac(cfg, env, seed=3)
    root = tmp_path_factory.mktemp("sweep") / "run"
    (root / "checkpoints").mkdir(parents=True)
    for n in (16, 48, 64):
        model.learn(16 if n == 16 else n - model.num_timesteps, reset_num_timesteps=False)
        model.save(root / "checkpoints" / f"steps_{n}.zip")
    model.save(root / "checkpoints" / "last.zip")
    (root / "config.json").write_text(json.dumps({"seed": 3, "config": cfg.to_dict()}))
    w = SummaryWriter(str(root / "tb"))
    for step, rew, succ in ((10, 1.0, 0.0), (40, 5.0, 0.25), (60, 3.0, 0.5)):
        w.add_scalar("rollout/ep_rew_mean", rew, step)
        w.add_scalar("rollout/success_rate", succ, step)
    w.close()
    return root, cfg


def test_value_at_is_the_last_logged_value_at_or_before():
    steps, vals = [10, 40, 60], [1.0, 5.0, 3.0]
    assert value_at(steps, vals, 40) == 5.0 and value_at(steps, vals, 59) == 5.0 and value_at(steps, vals, 99) == 3.0
    assert math.isnan(value_at(steps, vals, 9)) and math.isnan(value_at([], [], 100))


def test_checkpoints_in_range_and_on_a_grid(run):
    root, _ = run
    assert [n for n, _ in checkpoints(root)] == [16, 48, 64]
    assert [n for n, _ in checkpoints(root, from_steps=20)] == [48, 64]
    assert [n for n, _ in checkpoints(root, to_steps=48, every_steps=16)] == [16, 48]


def test_a_row_is_the_checkpoints_own_evaluation_and_the_logged_reward(run, tmp_path):
    from arm import load_arm_model
    from training.env import BatchedReachEnv
    from training.evaluation import ActorBatchController, run_kinematic_episodes
    from training.learners import load_sac
    from training.sac import SB3ActorAdapter
    from training.targets import sample_target_set

    root, cfg = run
    rows = sweep(root, tmp_path / "s.csv", seed=11, episodes=5, from_steps=48, to_steps=48, progress=False)
    assert [r.steps for r in rows] == [48]
    arm = load_arm_model()
    model = load_sac("sb3", root / "checkpoints" / "steps_48.zip", env=None)
    targets = sample_target_set(arm, 5, 11)
    m, _ = run_kinematic_episodes(ActorBatchController(SB3ActorAdapter(model)), targets, cfg.env, arm, False)
    # the return, summed here from the environment's own rewards step by step until each ends
    env = BatchedReachEnv(5, cfg.env, seed=0, arm=arm)
    obs, ret, done = env.reset(targets), np.zeros(5), np.zeros(5, bool)
    adapter = SB3ActorAdapter(model)
    while not done.all():
        res = env.step(adapter.act(obs))
        ret[~done] += res.reward[~done]
        done |= res.terminated | res.truncated
        obs = res.obs
    # (these tiny models succeed on none of the 5: the success check is structural; the final
    # errors and the return below are what can differ)
    # our float64 actor against SB3's float32 actions: float32 rounds an action by ~6e-8 of
    # Delta q_max = 0.17 rad, 300 steps move the hand < 1e-5 m / turn it < 1e-5 rad; 1e-4 is 10x room
    assert rows[0].success_rate == m["success_rate"]
    assert rows[0].final_position_error_m == pytest.approx(m["final_position_error_m"]["mean"], abs=1e-4)
    assert rows[0].final_orientation_error_rad == pytest.approx(m["final_orientation_error_rad"]["mean"], abs=1e-4)
    # rewards are float64 sums of the same steps: the float32 action's rounding bound as above,
    # carried by a per-step reward of O(1..700) over <= 300 steps: 1e-2 absolute is ample
    assert rows[0].return_mean == pytest.approx(ret.mean(), abs=1e-2)
    assert (rows[0].ep_rew_mean, rows[0].rollout_success_rate) == (5.0, 0.25)  # logged at 40 <= 48


def test_a_stopped_sweep_resumes_without_evaluating_twice(run, tmp_path, monkeypatch):
    root, _ = run
    out = tmp_path / "s.csv"
    first = sweep(root, out, seed=11, episodes=3, to_steps=16, progress=False)
    assert [r.steps for r in first] == [16]
    calls = []
    real = cs.evaluate_checkpoint

    def counting(path, *a):
        calls.append(path.name)
        return real(path, *a)

    monkeypatch.setattr(cs, "evaluate_checkpoint", counting)
    rows = sweep(root, out, seed=11, episodes=3, progress=False)
    assert calls == ["steps_48.zip", "steps_64.zip"]  # 16 is kept, not evaluated again
    # repr: the rows read back from the CSV are the same floats (repr round-trips; NaN != NaN)
    assert [r.steps for r in rows] == [16, 48, 64] and repr(rows[0]) == repr(first[0])
    with out.open() as f:
        assert [int(r["steps"]) for r in csv.DictReader(f)] == [16, 48, 64]
    calls.clear()
    assert repr(sweep(root, out, seed=11, episodes=3, progress=False)) == repr(rows) and calls == []


def test_refuses_the_report_seed_and_another_sweeps_file(run, tmp_path):
    root, _ = run
    with pytest.raises(SweepError, match="report seed"):
        sweep(root, tmp_path / "r.csv", seed=REPORT_SEED, episodes=3, progress=False)
    assert not (tmp_path / "r.csv").exists()
    out = tmp_path / "s.csv"
    sweep(root, out, seed=11, episodes=3, to_steps=16, progress=False)
    before = (out.read_text(), out.with_suffix(".json").read_text())
    with pytest.raises(SweepError, match="made for"):
        sweep(root, out, seed=11, episodes=4, progress=False)  # other targets: not the same sweep
    assert (out.read_text(), out.with_suffix(".json").read_text()) == before
    with pytest.raises(SweepError, match=r"\.csv"):
        sweep(root, tmp_path / "s_ent0.02", seed=11, episodes=3, progress=False)  # its sidecar would be s_ent0.json
    stray = tmp_path / "stray.csv"
    stray.write_text("a,b\n1,2\n")
    with pytest.raises(SweepError, match="sidecar"):
        sweep(root, stray, seed=11, episodes=3, progress=False)
    assert stray.read_text() == "a,b\n1,2\n"
    with pytest.raises(SweepError, match="no checkpoints"):
        sweep(root, tmp_path / "n.csv", seed=11, episodes=3, from_steps=10_000, progress=False)


def test_selections_pick_by_their_own_rule():
    nan = math.nan
    rows = [SweepRow(100, 0.30, 40.0, 0.1, 0.5, 250.0, 400.0, 0.5), SweepRow(200, 0.45, 42.0, 0.09, 0.4, 330.0, 380.0, 0.5),
            SweepRow(300, 0.35, 41.0, 0.1, 0.5, 260.0, 450.0, 0.55), SweepRow(400, 0.45, 39.0, 0.1, 0.5, 340.0, nan, nan)]
    s = selections(rows)
    assert s["max_ep_rew_mean"]["steps"] == 300
    assert s["max_return"]["steps"] == 400
    assert s["max_sweep_success"]["steps"] == 200  # a tie goes to the earlier checkpoint
    assert s["success_mean"] == pytest.approx(np.mean([0.30, 0.45, 0.35, 0.45]))
    assert (s["success_min"], s["success_max"], s["checkpoints"]) == (0.30, 0.45, 4)
    assert selections([]) == {}


def test_a_sweep_returns_the_asked_range_and_refuses_a_torn_file_or_a_remade_run(run, tmp_path):
    root, _ = run
    out = tmp_path / "s.csv"
    sweep(root, out, seed=11, episodes=3, progress=False)  # all three
    assert [r.steps for r in sweep(root, out, seed=11, episodes=3, from_steps=40, progress=False)] == [48, 64]
    good = out.read_text()
    out.write_text(good + "80,0.1")  # killed mid-row
    with pytest.raises(SweepError, match="torn"):
        sweep(root, out, seed=11, episodes=3, progress=False)
    assert out.read_text() == good + "80,0.1"
    out.write_text(good.replace("return_mean", "return"))
    with pytest.raises(SweepError, match="columns"):
        sweep(root, out, seed=11, episodes=3, progress=False)
    out.write_text(good)
    cfg = root / "config.json"
    before = cfg.read_text()
    try:  # the same path made again with another config: its rows are not this run's
        cfg.write_text(before.replace('"seed": 3', '"seed": 4'))
        with pytest.raises(SweepError, match="made for"):
            sweep(root, out, seed=11, episodes=3, progress=False)
    finally:
        cfg.write_text(before)
    assert out.read_text() == good
