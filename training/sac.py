"""SAC training on the batched kinematic environment (SB3, or SBX with ``learner = "sbx"``;
``training.learners``), resumable with its replay buffer.

Run directory layout:
    config.json             the full SACConfig of the run
    state.json              steps done, wall-clock, best evaluation so far
    progress.csv            one row per held-out evaluation
    status.json             steps, steps/s, ETA and the last held-out evaluation (every STATUS_EVERY_S)
    tb/                     TensorBoard logs (SB3 logger)
    checkpoints/last.zip    latest model (every checkpoint_every_steps)
    checkpoints/last_replay_buffer.pkl
    checkpoints/steps_<N>.zip  periodic snapshots (models only)
    best/model.zip          best held-out evaluation (success rate, then energy)
"""

from __future__ import annotations

import csv
import json
import logging
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from tqdm import tqdm

from arm import load_arm_model
from training.config import SACConfig, config_from_dict
from training.evaluation import ActorBatchController, run_kinematic_episodes
from training.learners import build_sac, load_sac, set_fixed_temperature
from training.targets import sample_target_set
from training.vec_env import ReachVecEnv


class SB3ActorAdapter:
    """Deterministic actions (tanh of the Gaussian mean) of an SB3 or SBX SAC model, batched."""

    def __init__(self, model) -> None:
        self.model = model

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=float)


@dataclass
class RunState:
    steps: int = 0
    wall_clock_s: float = 0.0
    best_success: float = -1.0
    best_energy_success_j: float = float("inf")
    best_steps: int = 0

    @classmethod
    def load(cls, path: Path) -> "RunState":
        return cls(**json.loads(path.read_text())) if path.exists() else cls()

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.__dict__, indent=2))
        tmp.replace(path)


#: the evaluation key of the energy a run selects on, by the metric its reward prices
SELECTION_ENERGY_KEY = {"net": "energy_success_j", "absolute": "energy_absolute_success_j",
                        "battery": "energy_battery_success_j"}


def _last_progress_row(path: Path) -> dict | None:
    """The last held-out evaluation of a run (``progress.csv``) as numbers, or None."""
    if not path.exists():
        return None
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: float(v) for k, v in rows[-1].items()} if rows else None


#: how often a run rewrites its status.json (steps, rate, ETA, last evaluation) [s]
STATUS_EVERY_S = 30.0


class TrainCallback(BaseCallback):
    """Progress bar, periodic held-out evaluation keeping the best, periodic checkpoints."""

    def __init__(self, cfg: SACConfig, run_dir: Path, state: RunState, total_steps: int) -> None:
        super().__init__()
        self.cfg, self.run_dir, self.state, self.total = cfg, run_dir, state, total_steps
        self.arm = load_arm_model()
        self.targets = sample_target_set(self.arm, cfg.eval_episodes, cfg.eval_seed)
        self.t_start = time.time()
        self.wall0 = state.wall_clock_s
        self.next_eval = (state.steps // cfg.eval_every_steps + 1) * cfg.eval_every_steps
        self.next_ckpt = (state.steps // cfg.checkpoint_every_steps + 1) * cfg.checkpoint_every_steps
        self.bar = tqdm(total=total_steps, initial=state.steps, unit="step", desc="train", smoothing=0.05)
        self.stop_requested = False
        self.last_eval: dict | None = _last_progress_row(run_dir / "progress.csv")
        self._rate_mark = (time.time(), state.steps)  # (wall time [s], steps) of the last status

    def request_stop(self, signum: int, _frame) -> None:
        """SIGTERM / SIGINT: end ``learn`` after this step; ``_on_training_end`` checkpoints."""
        logging.getLogger(__name__).warning("signal %d: stopping after this step and checkpointing", signum)
        self.stop_requested = True

    def _wall(self) -> float:
        return self.wall0 + time.time() - self.t_start

    def _on_step(self) -> bool:
        steps = self.model.num_timesteps
        self.bar.update(steps - self.bar.n)
        if steps >= self.next_eval:
            self.next_eval += self.cfg.eval_every_steps
            self.evaluate(steps)
        if steps >= self.next_ckpt:
            self.next_ckpt += self.cfg.checkpoint_every_steps
            self.checkpoint(steps, snapshot=True)
        if time.time() - self._rate_mark[0] >= STATUS_EVERY_S:
            self.write_status(steps)
        return not self.stop_requested

    def write_status(self, steps: int) -> None:
        """status.json: progress, the rate since the last status [env steps/s], the ETA at that
        rate [s] and the last held-out evaluation of this process."""
        now = time.time()
        t_mark, s_mark = self._rate_mark
        rate = (steps - s_mark) / (now - t_mark) if now > t_mark else 0.0
        self._rate_mark = (now, steps)
        status = {"steps": steps, "total_steps": self.total, "steps_per_s": round(rate, 1),
                  "eta_s": round((self.total - steps) / rate) if rate > 0 else None,
                  "wall_clock_s": round(self._wall(), 1), "learner": self.cfg.learner,
                  "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  # strict JSON: an energy with no success yet (inf in progress.csv) is null here
                  "last_eval": None if self.last_eval is None else
                  {k: (v if not isinstance(v, float) or np.isfinite(v) else None) for k, v in self.last_eval.items()}}
        tmp = self.run_dir / "status.tmp"
        tmp.write_text(json.dumps(status, indent=2))
        tmp.replace(self.run_dir / "status.json")

    def evaluate(self, steps: int) -> dict:
        m, _ = run_kinematic_episodes(ActorBatchController(SB3ActorAdapter(self.model)), self.targets, self.cfg.env, self.arm,
                                      progress=False, seed=self.cfg.eval_seed)
        succ = m["success_rate"]

        def mean_or_inf(key: str) -> float:
            v = m[key]["mean"]
            return float("inf") if v is None else v

        e_s = mean_or_inf(SELECTION_ENERGY_KEY[self.cfg.env.reward.energy_metric])  # selection energy [J]
        row = {"steps": steps, "wall_clock_s": round(self._wall(), 1), "success_rate": succ,
               "energy_success_j": mean_or_inf("energy_success_j"),
               "energy_absolute_success_j": mean_or_inf("energy_absolute_success_j"),
               "energy_all_j": m["energy_j"]["mean"],
               "final_position_error_m": m["final_position_error_m"]["mean"],
               "final_orientation_error_rad": m["final_orientation_error_rad"]["mean"],
               "duration_s": m["duration_s"]["mean"]}
        self.last_eval = row
        path = self.run_dir / "progress.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)
        self.logger.record("eval/success_rate", succ)
        self.logger.record("eval/energy_success_j", e_s)
        better = succ > self.state.best_success + 1e-9 or (
            abs(succ - self.state.best_success) <= 1e-9 and e_s < self.state.best_energy_success_j)
        if better:
            self.state.best_success, self.state.best_energy_success_j, self.state.best_steps = succ, e_s, steps
            (self.run_dir / "best").mkdir(exist_ok=True)
            self.model.save(self.run_dir / "best" / "model.zip")
            (self.run_dir / "best" / "eval.json").write_text(json.dumps({**m, "steps": steps}, indent=2))
        self.bar.write(f"[eval] steps={steps} success={succ:.3f} energy_success={e_s:.1f} J"
                       f" ({self.cfg.env.reward.energy_metric})"
                       f" best={self.state.best_success:.3f}@{self.state.best_steps}")
        self.state.steps, self.state.wall_clock_s = steps, self._wall()
        self.state.save(self.run_dir / "state.json")
        return m

    def checkpoint(self, steps: int, snapshot: bool) -> None:
        ck = self.run_dir / "checkpoints"
        ck.mkdir(exist_ok=True)
        self.model.save(ck / "last.zip")
        self.model.save_replay_buffer(ck / "last_replay_buffer.pkl")
        if snapshot:
            self.model.save(ck / f"steps_{steps}.zip")
        self.state.steps, self.state.wall_clock_s = steps, self._wall()
        self.state.save(self.run_dir / "state.json")

    def _on_training_end(self) -> None:
        self.checkpoint(self.model.num_timesteps, snapshot=False)
        self.bar.close()


#: what a run continued from another's checkpoint (``train(init_from=...)``) may set otherwise
#: than its source: the temperature (the ablation) and the step budget; every other field is
#: the source's, so the comparison is controlled
FORK_MAY_CHANGE = ("ent_coef", "total_steps")


class ForkError(ValueError):
    """A run that cannot start from the named run's checkpoint (``train(init_from=...)``);
    raised before anything trains. Attributes: ``source``, ``reason``."""

    def __init__(self, source: Path, reason: str) -> None:
        self.source, self.reason = source, reason
        super().__init__(reason)


def fork_source(cfg: SACConfig, src: Path) -> dict:
    """The checkpoint a new run starts from (``train(init_from=src)``), checked against ``cfg``:
    ``{"run", "steps", "last_sha256"}``. A ForkError (a ValueError) where the source is no finished
    checkpoint of the same configuration, the temperature is not fixed, or the budget does
    not go beyond the source's steps."""
    import hashlib
    from dataclasses import fields

    last, buf = src / "checkpoints" / "last.zip", src / "checkpoints" / "last_replay_buffer.pkl"
    if not all(p.is_file() for p in (src / "config.json", src / "state.json", last, buf)):
        raise ForkError(src, f"{src} is no run with a checkpoint and its replay buffer (config.json, state.json, "
                         "checkpoints/last.zip, checkpoints/last_replay_buffer.pkl)")
    src_cfg = config_from_dict(json.loads((src / "config.json").read_text())["config"])
    differ = [f.name for f in fields(SACConfig) if f.name not in FORK_MAY_CHANGE
              and getattr(cfg, f.name) != getattr(src_cfg, f.name)]
    if differ:
        raise ForkError(src, f"a run from {src}'s checkpoint may change only {FORK_MAY_CHANGE}; this config "
                         f"also changes {differ}")
    if isinstance(cfg.ent_coef_value(), str):
        raise ForkError(src, f"a run from another's checkpoint holds a fixed temperature; ent_coef = {cfg.ent_coef!r}")
    steps = RunState.load(src / "state.json").steps
    if cfg.total_steps <= steps:
        raise ForkError(src, f"{src} is at {steps} steps: total_steps {cfg.total_steps} leaves nothing to train")
    return {"run": str(src), "steps": steps, "last_sha256": hashlib.sha256(last.read_bytes()).hexdigest()}


def train(cfg: SACConfig | None, run_dir: str | Path, seed: int = 0, resume: bool = False,
          init_from: str | Path | None = None) -> RunState:
    """Train (or resume) a run in ``run_dir`` until ``cfg.total_steps`` environment steps.

    A resumed run keeps the config and seed it started with; ``cfg`` then only gives its
    step budget, which may extend the saved one, never shrink it (a ValueError); ``None``
    keeps the saved budget.

    ``init_from`` (a new run only): start from that run's last checkpoint and replay buffer,
    with its step count, under ``cfg``'s fixed temperature (``FORK_MAY_CHANGE``: nothing else
    may differ); ``config.json`` names the source and its checkpoint's sha256. Resumed like any
    run afterwards."""
    run_dir = Path(run_dir)
    fork = None
    if init_from is not None:
        if resume or cfg is None:
            raise ValueError("init_from starts a new run: it needs the new run's config and no resume")
        fork = fork_source(cfg, Path(init_from))
    if resume:
        saved = json.loads((run_dir / "config.json").read_text())
        seed = saved["seed"]
        cfg_saved = config_from_dict(saved["config"])
        budget = cfg_saved.total_steps if cfg is None else cfg.total_steps
        if budget < cfg_saved.total_steps:
            raise ValueError(f"{run_dir} was started for {cfg_saved.total_steps} steps: a resume may extend "
                             f"its budget, not shrink it to {budget}")
        cfg = cfg_saved if budget == cfg_saved.total_steps else \
            config_from_dict({**saved["config"], "total_steps": budget})
    else:
        if cfg is None:
            raise ValueError("a new run needs its config")
        if (run_dir / "checkpoints" / "last.zip").exists():
            raise FileExistsError(f"{run_dir} already holds a run; use --resume")
        run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    saved_run = {"seed": seed, "config": cfg.to_dict()}
    if fork is not None:
        saved_run["init_from"] = fork
    elif resume and "init_from" in saved:
        saved_run["init_from"] = saved["init_from"]
    (run_dir / "config.json").write_text(json.dumps(saved_run, indent=2))
    state = RunState.load(run_dir / "state.json") if resume else RunState()
    if fork is not None:
        state.steps = fork["steps"]
    env = ReachVecEnv(cfg.n_envs, cfg.env, seed=seed + 17 * (state.steps // 1000 + 1))
    if resume or fork is not None:
        src = run_dir if resume else Path(init_from)
        model = load_sac(cfg.learner, src / "checkpoints" / "last.zip", env)
        model.load_replay_buffer(src / "checkpoints" / "last_replay_buffer.pkl")
        state.steps = model.num_timesteps
        if fork is not None:
            if model.num_timesteps != fork["steps"]:  # the source moved on between the check and the load
                raise ForkError(src, f"{src}'s checkpoint is at {model.num_timesteps} steps, its state.json said "
                                 f"{fork['steps']}: is it still training? Fork a run that has stopped")
            set_fixed_temperature(model, cfg.learner, cfg.ent_coef_value())
    else:
        model = build_sac(cfg, env, seed)
        if cfg.zero_init_actor_mean:
            with torch.no_grad():  # deterministic residual starts at exactly 0
                model.policy.actor.mu.weight.zero_()
                model.policy.actor.mu.bias.zero_()
        if cfg.actor_log_std_init is not None:
            with torch.no_grad():  # exploration noise starts small and state-independent
                model.policy.actor.log_std.weight.zero_()
                model.policy.actor.log_std.bias.fill_(cfg.actor_log_std_init)
    model.set_logger(configure(str(run_dir / "tb"), ["csv", "tensorboard"]))
    remaining = cfg.total_steps - model.num_timesteps
    if remaining > 0:
        cb = TrainCallback(cfg, run_dir, state, cfg.total_steps)
        # a stopped run checkpoints on its way out and resumes from where it stopped
        previous = {sig: signal.signal(sig, cb.request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False, log_interval=10)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if cb.stop_requested:
            return RunState.load(run_dir / "state.json")
    if not (run_dir / "best" / "model.zip").exists():  # no periodic evaluation ran: evaluate once now
        cb = TrainCallback(cfg, run_dir, state, cfg.total_steps)
        cb.init_callback(model)
        cb.evaluate(model.num_timesteps)
        cb.bar.close()
    return RunState.load(run_dir / "state.json")
