"""The SAC learner behind ``training.sac``: Stable-Baselines3 (torch, the default) or SBX
(``sbx-rl``, the JAX port of Stable Baselines with the same API; issue 29).

Both take the same constructor arguments from :class:`training.config.SACConfig`, the same
callbacks, ``save``/``load`` and ``save_replay_buffer``/``load_replay_buffer``; SBX runs the
``gradient_steps`` updates of one ``train`` call as one compiled JAX loop, which is what makes
it faster on the paper's 4 gradient steps per update (``benchmarks/bench_learner.py``).
SBX is an optional training dependency (``pip install -e '.[train]'``) imported only here and
only when asked for.
"""

from __future__ import annotations

import os

#: the learners ``SACConfig.learner`` may name
LEARNERS = ("sb3", "sbx")

SBX_MISSING = ("learner = 'sbx' needs sbx-rl (the JAX port of Stable Baselines; CPU JAX): "
               "pip install -e '.[train]' or pip install 'sbx-rl==0.28.0'")


def sbx_available() -> bool:
    """Whether ``sbx-rl`` (and JAX) import here."""
    try:
        import sbx  # noqa: F401
    except ImportError:
        return False
    return True


def limit_jax_threads(n_threads: int) -> None:
    """Ask XLA's CPU backend for ``n_threads`` intra-op threads; only effective before JAX is
    first imported (XLA reads ``XLA_FLAGS`` once). One thread is the run-per-core layout of
    ``SACConfig.torch_threads``."""
    if n_threads == 1:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false"
                                       " intra_op_parallelism_threads=1").strip()


def sac_class(learner: str):
    """The SAC class of ``learner`` ("sb3" or "sbx"); a clear ImportError when SBX is missing."""
    if learner == "sb3":
        from stable_baselines3 import SAC
        return SAC
    if learner == "sbx":
        try:
            from sbx import SAC
        except ImportError as exc:
            raise ImportError(SBX_MISSING) from exc
        return SAC
    raise ValueError(f"learner must be one of {LEARNERS}, got {learner!r}")


def build_sac(cfg, env, seed: int):
    """A new SAC model of ``cfg.learner`` with the config's hyper-parameters (tab:sac_hyperparams)."""
    if cfg.learner == "sbx" and (cfg.zero_init_actor_mean or cfg.actor_log_std_init is not None):
        raise ValueError("zero_init_actor_mean and actor_log_std_init reach into the torch actor: "
                         "learner 'sbx' does not support them")
    if cfg.learner == "sbx":
        limit_jax_threads(cfg.torch_threads)
    cls = sac_class(cfg.learner)
    kwargs = dict(learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
                  learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau_soft,
                  gamma=cfg.gamma, train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                  ent_coef=cfg.ent_coef_value(), policy_kwargs={"net_arch": list(cfg.net_arch)},
                  seed=seed, verbose=0)
    if cfg.learner == "sb3":
        kwargs["device"] = "cpu"
    return cls("MlpPolicy", env, **kwargs)


def set_fixed_temperature(model, learner: str, alpha: float) -> None:
    """Hold SAC's temperature of a loaded ``model`` at ``alpha`` [-] from its next update on
    (a run continued from another's checkpoint under another temperature, issue 29's
    ablation). Both learners build a fixed temperature from their ``ent_coef`` setting when a
    model is set up; this is that state set on a model that was tuning its own: SB3's
    ``ent_coef_tensor`` without the log-temperature optimiser; SBX's ``ConstantEntropyCoef``
    (its parameter gets no gradient). ``save``/``load`` keep it (both pickle the setting; SBX
    also its state). A ValueError for alpha <= 0 or not finite."""
    import math

    if isinstance(alpha, bool) or not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha > 0):
        raise ValueError(f"a fixed temperature must be a number > 0, got {alpha!r}")
    alpha = float(alpha)
    if learner == "sb3":
        import torch

        model.ent_coef = alpha
        model.log_ent_coef = None
        model.ent_coef_optimizer = None
        model.ent_coef_tensor = torch.tensor(alpha, device=model.device)
        return
    if learner == "sbx":
        import jax
        import optax
        from flax.training.train_state import TrainState
        from sbx.sac.sac import ConstantEntropyCoef

        model.ent_coef_init = alpha
        model.ent_coef = ConstantEntropyCoef(alpha)
        model.ent_coef_state = TrainState.create(apply_fn=model.ent_coef.apply,
                                                 params=model.ent_coef.init(jax.random.PRNGKey(0))["params"],
                                                 tx=optax.adam(learning_rate=model.lr_schedule(1)))
        return
    raise ValueError(f"learner must be one of {LEARNERS}, got {learner!r}")


def temperature(model, learner: str) -> float:
    """SAC's temperature alpha_ent [-] the model's next update uses."""
    if learner == "sb3":
        if model.log_ent_coef is not None:
            import torch

            return float(torch.exp(model.log_ent_coef.detach()).item())
        return float(model.ent_coef_tensor.item())
    return float(model.ent_coef_state.apply_fn({"params": model.ent_coef_state.params}))


def load_sac(learner: str, path, env):
    """A saved model of ``learner`` bound to ``env``."""
    if learner == "sbx":
        return sac_class("sbx").load(path, env=env)
    return sac_class("sb3").load(path, env=env, device="cpu")


def resolve_checkpoint(run_dir, checkpoint: str):
    """The model file of ``checkpoint`` in a run: "best" (the held-out selection), "last"
    (where the run is) or a path; FileNotFoundError where there is none."""
    from pathlib import Path

    run_dir = Path(run_dir)
    ck = {"best": run_dir / "best" / "model.zip", "last": run_dir / "checkpoints" / "last.zip"}.get(
        checkpoint, Path(checkpoint))
    if not ck.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ck}")
    return ck


def sbx_actor_layers(model) -> list[tuple]:
    """An SBX SAC actor's dense layers as float32 (kernel (in, out), bias) pairs, in order: the
    hidden layers, the mean head, the log-std head (sbx 0.28's ``SquashedGaussianActor``:
    ``Dense_0 .. Dense_<L-1>``, then ``Dense_<L>`` the mean, ``Dense_<L+1>`` the log std). A
    ValueError for any other layout."""
    params = model.policy.actor_state.params["params"] if "params" in model.policy.actor_state.params \
        else model.policy.actor_state.params
    hidden = len(model.policy.net_arch_pi) if hasattr(model.policy, "net_arch_pi") else None
    dense = sorted((k for k in params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    hidden = len(dense) - 2 if hidden is None else hidden
    if len(dense) != hidden + 2:
        raise ValueError(f"unexpected SBX actor layout: {dense} for {hidden} hidden layers")
    return [(np_array(params[k]["kernel"]), np_array(params[k]["bias"])) for k in dense]


def sbx_actor_state_dict(model) -> dict:
    """An SBX SAC actor's deterministic path as :class:`policy_runtime.torch_actor.MLPActor`'s
    state dict (``latent_pi.<2i>.*`` for the hidden layers, ``mu.*`` for the mean head): flax
    kernels are (in, out), torch weights (out, in). The log-std head is not part of the
    deterministic actor."""
    import torch

    layers = sbx_actor_layers(model)[:-1]
    sd = {}
    for i, (kernel, bias) in enumerate(layers):
        prefix = f"latent_pi.{2 * i}" if i < len(layers) - 1 else "mu"
        sd[f"{prefix}.weight"] = torch.tensor(kernel.T.copy())
        sd[f"{prefix}.bias"] = torch.tensor(bias.copy())
    return sd


def np_array(x):
    """A JAX array as a float32 numpy array."""
    import numpy as np

    return np.asarray(x, dtype=np.float32)
