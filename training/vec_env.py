"""Stable-Baselines3 ``VecEnv`` over :class:`training.env.BatchedReachEnv` (auto-reset)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from training.env import BatchedReachEnv, ReachEnvConfig


class ReachVecEnv(VecEnv):
    """N environments in one process; finished ones reset at once (SB3 convention:
    ``terminal_observation`` and ``TimeLimit.truncated`` in their infos)."""

    def __init__(self, num_envs: int, config: ReachEnvConfig, seed: int) -> None:
        self.env = BatchedReachEnv(num_envs, config, seed)
        obs_space = gym.spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
        act_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        super().__init__(num_envs, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self.episode_returns = np.zeros(num_envs)
        self.episode_lengths = np.zeros(num_envs, dtype=int)

    def reset(self):
        self.episode_returns[:] = 0
        self.episode_lengths[:] = 0
        return self.env.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=float)

    def step_wait(self):
        res = self.env.step(self._actions)
        self.episode_returns += res.reward
        self.episode_lengths += 1
        done = res.terminated | res.truncated
        infos = [{} for _ in range(self.num_envs)]
        obs = res.obs
        if np.any(done):
            idx = np.flatnonzero(done)
            for i in idx:
                infos[i] = {
                    "terminal_observation": obs[i].copy(),
                    "TimeLimit.truncated": bool(res.truncated[i] and not res.terminated[i]),
                    "episode": {"r": float(self.episode_returns[i]), "l": int(self.episode_lengths[i])},
                    "is_success": bool(res.terminated[i]),
                }
            self.episode_returns[idx] = 0
            self.episode_lengths[idx] = 0
            obs = self.env.reset_indices(idx)
        return obs, res.reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name, None)] * len(self._idx(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [None] * len(self._idx(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._idx(indices))

    def seed(self, seed=None):
        if seed is not None:
            self.env.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def _idx(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices
