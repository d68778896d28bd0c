"""Typed training configuration; defaults are the paper's tab:sac_hyperparams.

A TOML file overrides fields: top-level keys for :class:`SACConfig`, an ``[env]``
table for :class:`training.env.ReachEnvConfig`, ``[env.reward]`` for its weights.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from training.env import ReachEnvConfig, RewardWeights


@dataclass(frozen=True)
class SACConfig:
    """SAC and run settings (tab:sac_hyperparams unless noted)."""

    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau_soft: float = 0.005
    buffer_size: int = 500_000
    batch_size: int = 256
    learning_starts: int = 25_000
    train_freq: int = 1
    gradient_steps: int = 4
    net_arch: tuple[int, ...] = (256, 256)
    #: temperature alpha_ent: "auto" (tab:sac_hyperparams, tuned toward entropy -dim(A), from 1),
    #: "auto_<x>" (tuned, from x) or a fixed alpha_ent > 0 (a number, or its string) [-]
    ent_coef: str | float = "auto"
    n_envs: int = 8                          # sec:training: 8 parallel environments
    total_steps: int = 5_000_000             # sec:lineage
    checkpoint_every_steps: int = 100_000    # sec:lineage: CheckpointCallback every 1e5
    eval_every_steps: int = 50_000           # ours: deterministic held-out evaluation period
    eval_episodes: int = 200                 # ours: n >= 200 held-out targets
    eval_seed: int = 1_000_003               # ours: held-out selection targets (never the report seed)
    torch_threads: int = 1                   # ours: one torch thread per run on the 2-core machine
    zero_init_actor_mean: bool = False       # ours: start a residual actor at a_policy = 0 (mean head zeroed)
    actor_log_std_init: float | None = None  # ours: initial log std of the actor (log-std head zeroed, bias set)
    #: ours (issue 29): "sb3" (Stable-Baselines3, torch) or "sbx" (sbx-rl, JAX; the same
    #: algorithm and hyper-parameters, faster on 4 gradient steps per update)
    learner: str = "sb3"
    env: ReachEnvConfig = field(default_factory=ReachEnvConfig)

    def __post_init__(self) -> None:
        from training.learners import LEARNERS

        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        self.ent_coef_value()  # refuses a malformed temperature before a run starts

    def ent_coef_value(self) -> str | float:
        """``ent_coef`` as both learners take it: "auto" / "auto_<x>" as is, a fixed temperature
        as a float (SBX refuses its string). A ValueError for anything else."""
        v = self.ent_coef
        if isinstance(v, bool):  # TOML's true is no temperature (float(True) would be 1)
            raise ValueError(f"ent_coef must be 'auto', 'auto_<x>' or a fixed temperature, x > 0, got {v!r}")
        try:
            x = float(v.split("_", 1)[1]) if isinstance(v, str) and v.startswith("auto_") else (
                None if v == "auto" else float(v))
        except (TypeError, ValueError):
            x = float("nan")
        if x is not None and not (x > 0.0 and x < float("inf")):
            raise ValueError(f"ent_coef must be 'auto', 'auto_<x>' or a fixed temperature, x > 0, got {v!r}")
        return v if isinstance(v, str) and v.startswith("auto") else float(v)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net_arch"] = list(self.net_arch)
        return d


def _override(obj, values: dict, where: str):
    names = {f.name for f in fields(obj)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown keys in {where}: {sorted(unknown)}")
    return replace(obj, **values)


def load_config(path: str | Path | None = None, **overrides) -> SACConfig:
    """Paper defaults, then the TOML file, then keyword overrides (None values ignored)."""
    cfg = SACConfig()
    if path is not None:
        doc = tomllib.loads(Path(path).read_text())
        env_doc = dict(doc.pop("env", {}))
        reward_doc = env_doc.pop("reward", {})
        env = _override(cfg.env, env_doc, "[env]")
        env = replace(env, reward=_override(env.reward, reward_doc, "[env.reward]"))
        if "net_arch" in doc:
            doc["net_arch"] = tuple(doc["net_arch"])
        cfg = _override(cfg, doc, "config")
        cfg = replace(cfg, env=env)
    clean = {k: v for k, v in overrides.items() if v is not None}
    return _override(cfg, clean, "overrides") if clean else cfg


def config_from_dict(d: dict) -> SACConfig:
    """Inverse of :meth:`SACConfig.to_dict`."""
    d = dict(d)
    env = dict(d.pop("env"))
    reward = RewardWeights(**env.pop("reward"))
    from policy_runtime.mdp import MDPConstants

    mdp = MDPConstants(**env.pop("mdp"))
    d["net_arch"] = tuple(d["net_arch"])
    return SACConfig(**d, env=ReachEnvConfig(mdp=mdp, reward=reward, **env))


def env_config_from_card(card: dict) -> ReachEnvConfig:
    """The environment configuration an actor was trained with (from its card)."""
    return config_from_dict(card["training"]["config"]).env
