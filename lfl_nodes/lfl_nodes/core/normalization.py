"""Running observation statistics (parallel Welford / Chan et al. update).

Written here rather than taken from gymnasium's NormalizeObservation wrapper because LfL needs
the statistics as data: frozen during a rollout, sent to the observer with each policy, and
applied unchanged to the observer's own policy.
"""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Observation statistics (mean, var, count): what a policy acts on, updated as data comes in."""

    def __init__(self, dim: int, epsilon: float = 1e-4):
        self.mean = np.zeros(dim, np.float64)
        self.var = np.ones(dim, np.float64)
        self.count = epsilon

    @classmethod
    def of(cls, mean, var, count: float = 1.0) -> RunningMeanStd:
        """Statistics held as data (a snapshot, a message, a checkpoint header), copied as float64."""
        mean, var = np.array(mean, np.float64).reshape(-1), np.array(var, np.float64).reshape(-1)
        if mean.shape != var.shape:
            raise ValueError(f"obs mean and var differ in size: {mean.shape[0]} and {var.shape[0]}")
        out = cls(mean.shape[0])
        out.mean, out.var, out.count = mean, var, float(count)
        return out

    def update(self, x: np.ndarray) -> None:
        """Fold a batch (B, dim) into the statistics."""
        x = np.asarray(x, np.float64)
        b_mean, b_var, b = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = b_mean - self.mean
        total = self.count + b
        self.mean = self.mean + delta * b / total
        self.var = (self.var * self.count + b_var * b + delta**2 * self.count * b / total) / total
        self.count = total

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip).astype(np.float32)


class ReturnScaler:
    """Reward scaling as SB3's VecNormalize and OpenAI baselines' VecNormalize do it: rewards
    divided by the running std of each env's discounted return (reset at every episode end,
    truncation included, as they do), then clipped.
    Written here because those wrappers scale inside ``step``: PPO here learns from rewards that a
    ``reward_fn`` computes once per rollout, after the steps, so the scaling has to follow it.
    A rollout is scaled by statistics that include its own returns (a per-step wrapper folds them
    in step by step: the same once the statistics have settled)."""

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0):
        self.gamma, self.clip = gamma, clip
        self.ret = np.zeros(num_envs, np.float64)
        self.stats = RunningMeanStd(1)
        self.source = None

    @property
    def std(self) -> float:
        return float(np.sqrt(self.stats.var[0] + 1e-8))

    def __call__(self, rewards: np.ndarray, dones: np.ndarray, source=None) -> np.ndarray:
        """(T, N) rewards and episode ends (terminated or truncated) -> (T, N) scaled rewards.
        ``source``: the reward model's version; a new one starts the statistics afresh (its
        rewards are on a scale of their own, which old statistics would take many updates to reach)."""
        if source != self.source:
            self.ret[:], self.stats, self.source = 0.0, RunningMeanStd(1), source
        returns = np.empty(rewards.shape, np.float64)
        for t in range(rewards.shape[0]):
            self.ret = self.ret * self.gamma + rewards[t]
            returns[t] = self.ret
            self.ret[dones[t]] = 0.0
        self.stats.update(returns.reshape(-1, 1))
        return np.clip(rewards / self.std, -self.clip, self.clip).astype(np.float32)
