"""Kinematic environment throughput (env steps/s, one process, auto-reset included).

Goal (issue 2): >= 20,000 steps/s single process. Paper: 1,000-1,700 steps/s with 8
processes and a GPU, training included.
"""

from __future__ import annotations

import time

import numpy as np


def bench(num_envs: int, layout: str = "paper21", mode: str = "incremental", seconds: float = 2.0) -> float:
    from training.env import ReachEnvConfig
    from training.vec_env import ReachVecEnv

    env = ReachVecEnv(num_envs, ReachEnvConfig(observation_layout=layout, action_mode=mode), seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (64, num_envs, 7))
    steps, k = 0, 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.step_async(actions[k % 64])
        env.step_wait()
        steps += num_envs
        k += 1
    return steps / (time.perf_counter() - t0)


def main() -> None:
    print("# kinematic env throughput, single process (random actions, auto-reset)")
    for n in (1, 8, 64):
        print(f"env_steps_per_s[paper21, n_envs={n}] = {bench(n):.0f}")
    print(f"env_steps_per_s[ik28 residual, n_envs=8] = {bench(8, 'ik28', 'residual_attractor'):.0f}")


if __name__ == "__main__":
    main()
