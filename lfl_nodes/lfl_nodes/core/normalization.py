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
