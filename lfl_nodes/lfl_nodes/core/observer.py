"""The observer's own policy (spec sec. 5): PPO on the recovered reward, never the true one,
initialised from the cloned last observed policy, with the learner's normalisation statistics.

``SwappableReward`` lets a newer reward model replace the current one between steps (the
observer_policy node receives versions online).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np

from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.ppo import PPOConfig, UpdateResult, train
from lfl_nodes.core.reward_model import RewardFunction, RewardModelResult


class SwappableReward:
    """A reward function whose model can be replaced from another thread."""

    def __init__(self, fn: RewardFunction, version: int = 1):
        self._fn, self.version = fn, version
        self._lock = threading.Lock()

    def swap(self, fn: RewardFunction, version: int) -> None:
        with self._lock:
            self._fn, self.version = fn, version

    def __call__(self, obs, act, next_obs=None) -> np.ndarray:
        with self._lock:
            fn = self._fn
        return fn(obs, act, next_obs)


def reward_function(model: RewardModelResult) -> RewardFunction:
    return RewardFunction(model.reward_state, model.architecture, model.norm)


def train_observer(model: RewardModelResult, cfg: PPOConfig, reward: SwappableReward | None = None
                   ) -> Iterator[UpdateResult]:  # fmt: skip
    """PPO on the recovered reward from the cloned policy; yields after each update."""
    yield from train_from_clone(model, cfg, reward or SwappableReward(reward_function(model)))


def train_from_clone(model: RewardModelResult, cfg: PPOConfig, reward_fn: Callable | None) -> Iterator[UpdateResult]:
    """PPO from ``model``'s cloned policy and normalisation on ``reward_fn`` (None: the environment's
    true reward, a reference no observer has); yields after each update. Every arm of the Table 3
    benchmark trains through here, so they differ in their reward alone."""
    yield from observer_ppo(cfg, model.cloned_policy, model.norm, reward_fn)


def observer_ppo(cfg: PPOConfig, init_actor: dict, norm: RunningMeanStd, reward_fn: Callable | None
                 ) -> Iterator[UpdateResult]:  # fmt: skip
    """The observer's PPO, the one function the observer_policy node, observer_train and the
    benchmarks train with: from ``init_actor`` on the frozen statistics ``norm``, learning from
    ``reward_fn``, recording nothing."""
    cfg = replace(cfg, record_env=-1, publish_envs="")
    yield from train(cfg, reward_fn=reward_fn, init_actor=init_actor, obs_norm=norm)
