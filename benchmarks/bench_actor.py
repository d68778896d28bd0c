"""Frozen-actor inference latency (one observation, CPU) and SAC training throughput."""

from __future__ import annotations

import tempfile
import time

import numpy as np
import torch


def actor_latency(n: int = 2000) -> dict:
    from policy_runtime.actor import load_actor

    torch.set_num_threads(1)
    actor = load_actor()
    obs = np.random.default_rng(0).normal(size=(n, actor.obs_spec.dim)).astype(np.float32)
    for o in obs[:100]:
        actor.act(o)
    dt = []
    for o in obs:
        t = time.perf_counter()
        actor.act(o)
        dt.append(time.perf_counter() - t)
    d = np.array(dt) * 1e6
    return {"name": actor.name, "p50_us": float(np.percentile(d, 50)), "p99_us": float(np.percentile(d, 99))}


def training_throughput(steps: int = 3000, gradient_steps: int = 1) -> dict:
    from training.config import load_config
    from training.sac import train

    cfg = load_config(None, total_steps=steps, learning_starts=500, eval_every_steps=10**9,
                      checkpoint_every_steps=10**9, eval_episodes=10, gradient_steps=gradient_steps)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        train(cfg, f"{d}/run", seed=0)
        wall = time.perf_counter() - t
    learn_steps = steps - 500
    updates = learn_steps / cfg.n_envs * gradient_steps
    return {"env_steps_per_s": steps / wall, "updates_per_s": updates / wall, "gradient_steps": gradient_steps}


def main() -> None:
    a = actor_latency()
    print(f"actor_inference_us[{a['name']}] p50 = {a['p50_us']:.1f}  p99 = {a['p99_us']:.1f}")
    for gs in (1, 4):
        t = training_throughput(gradient_steps=gs)
        print(f"sac_training[gradient_steps={gs}, 8 envs, batch 256] env_steps_per_s = {t['env_steps_per_s']:.0f}"
              f"  updates_per_s = {t['updates_per_s']:.0f}  (incl. start-up and a final held-out eval)")


if __name__ == "__main__":
    main()
