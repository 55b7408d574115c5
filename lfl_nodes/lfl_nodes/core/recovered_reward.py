"""The recovered reward as a Gymnasium wrapper, so any RL library (Stable-Baselines3, CleanRL, ...)
trains on it:

    env = RecoveredReward(gym.make("HalfCheetah-v5"), "out/observer/checkpoints/reward_v0001.json")

The checkpoint is verified (sha256 of header and weights) before it is used; the env's own reward
stays readable as ``info["true_reward"]``."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from lfl_nodes.core.checkpoint import CheckpointError, decode_tensors, load_checkpoint
from lfl_nodes.core.reward_model import REWARD_KINDS, RewardFunction


class RecoveredReward(gym.Wrapper):
    """r(s, a) of a neural reward checkpoint in place of the env's reward (the model's own
    observation normalisation and absorbing-state offset applied)."""

    def __init__(self, env: gym.Env, checkpoint: str | Path):
        super().__init__(env)
        header, weights, _ = load_checkpoint(Path(checkpoint))
        arch = header.architecture
        if arch.get("kind") not in REWARD_KINDS:
            raise CheckpointError(f"{checkpoint}: a {arch.get('kind')!r} reward is not for a Gymnasium env "
                                  f"(the neural ones are: {', '.join(REWARD_KINDS)})")  # fmt: skip
        obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
        if (arch.get("obs_dim"), arch.get("act_dim")) != (obs_dim, act_dim):
            raise CheckpointError(f"{checkpoint}: the model is for (obs, act) = ({arch.get('obs_dim')}, "
                                  f"{arch.get('act_dim')}), the env has ({obs_dim}, {act_dim})")  # fmt: skip
        tensors = decode_tensors(weights, header.sha256, str(checkpoint))
        self.reward_fn = RewardFunction({k: torch.as_tensor(v) for k, v in tensors.items()}, arch, header.norm)
        self.header = header
        self._obs: np.ndarray | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = np.asarray(obs, np.float32).reshape(-1)
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("RecoveredReward.step before reset")
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        a = np.asarray(action, np.float32).reshape(1, -1)
        r = float(self.reward_fn(self._obs[None], a)[0])
        self._obs = np.asarray(obs, np.float32).reshape(-1)
        return obs, r, terminated, truncated, {**info, "true_reward": float(true_reward)}
