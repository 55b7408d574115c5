"""The observer's own policy (spec sec. 5): PPO on the recovered reward, never the true one,
initialised from the cloned last observed policy, with the learner's normalisation statistics.

``SwappableReward`` lets a newer reward model replace the current one between steps (the
observer_policy node receives versions online); ``observer_ppo_worker`` is that node's PPO child
process, ``REFUSE_REASONS`` what the node counts the reward models it refuses by.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy import Scores, evaluate_both
from lfl_nodes.core.policy_file import write_policy
from lfl_nodes.core.ppo import PPOConfig, UpdateResult, train
from lfl_nodes.core.provenance import git_commit
from lfl_nodes.core.reward_model import RewardFunction, RewardModelResult

# Why the observer policy refuses a RewardModel (counted per reason, readable on its status service):
# another run than the one it follows; a version not newer than its model's; bytes whose sha256 is not
# the header's; a header or payload that cannot be read; one that does not fit the env (kind, dims,
# shapes, normalisation, the cloned policy's net); weights that are NaN or Inf; a first MuJoCo model
# without the cloned policy PPO starts from.
REFUSE_REASONS = ("foreign_run", "not_newer", "checksum", "malformed", "wrong_env", "not_finite", "no_policy",
                  "out_of_range", "unusable", "superseded")  # fmt: skip


class SwappableReward:
    """A reward function whose model can be replaced from another thread (``swap``), or by
    ``poll``, called before each use. ``version`` names the model in use: PPO's reward scaling
    starts afresh when it changes."""

    def __init__(self, fn: RewardFunction, version: int = 1, poll: Callable[[], None] | None = None):
        self._fn, self.version, self.poll = fn, version, poll
        self._lock = threading.Lock()

    def swap(self, fn: RewardFunction, version: int) -> None:
        with self._lock:
            self._fn, self.version = fn, version

    def __call__(self, obs, act, next_obs=None) -> np.ndarray:
        if self.poll is not None:
            self.poll()
        with self._lock:
            fn = self._fn
        return fn(obs, act, next_obs)


def reward_function(model: RewardModelResult) -> RewardFunction:
    return RewardFunction(model.reward_state, model.architecture, model.norm)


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


@dataclass
class WorkerModel:
    """A verified reward model as the PPO child gets it (numpy only: torch tensors would travel
    as shared-memory handles that die with their process)."""

    version: int
    tensors: dict[str, np.ndarray]
    architecture: dict
    obs_mean: np.ndarray
    obs_var: np.ndarray
    obs_count: float
    run_id: str = ""  # the learner run it was fitted on and its weights' sha256: the saved policy's provenance
    sha256: str = ""

    def reward(self) -> RewardFunction:
        norm = RunningMeanStd.of(self.obs_mean, self.obs_var, self.obs_count)
        return RewardFunction({k: torch.as_tensor(v) for k, v in self.tensors.items()}, self.architecture, norm)


@dataclass
class ObserverUpdate:
    """One PPO update of the observer's child, for the node (plain values: it crosses processes)."""

    index: int  # 1-based
    env_steps: int
    steps_per_second: float
    version: int  # the reward model it trained on
    bc: Scores  # the cloned policy's
    losses: dict[str, float]
    timings: dict[str, float]
    evaluation: Scores | None = None  # this update's policy, when evaluated


@dataclass
class Switched:
    version: int  # the child now trains on this reward model


def observer_ppo_worker(cfg: PPOConfig, actor, stats, model, node_cfg, out, models, stop) -> None:
    """PPO on the recovered reward in the child process. ``model`` and what arrives on ``models``:
    WorkerModel; ``node_cfg``: the node's ObserverPolicyConfig. Sends an ObserverUpdate per update
    (scored every ``node_cfg.eval_every`` and after the last), Switched; None at the end."""

    current = [model]  # the model in use, for the saved policy's provenance

    def load(m: WorkerModel):
        current[0] = m
        return m.reward(), m.version

    try:

        def newest() -> None:  # a newer model, between two rollouts
            try:
                while True:
                    reward.swap(*load(models.get_nowait()))
                    out.put(Switched(reward.version))
            except queue.Empty:
                pass

        reward = SwappableReward(*load(model), poll=newest)

        every, actor = node_cfg.eval_every, {k: torch.as_tensor(v) for k, v in actor.items()}

        def score(a) -> Scores:
            return evaluate_both(a, stats, cfg.env_id, node_cfg.eval_episodes, node_cfg.eval_seed, cfg.hidden,
                                 cfg.clip_obs)  # fmt: skip

        bc = score(actor)
        commit = git_commit() if node_cfg.policy_dir else ""  # once: git runs are not per evaluation
        for u in observer_ppo(cfg, actor, stats, reward):
            if stop.is_set():
                break
            k = u.policy_index + 1
            ev = None
            if k == cfg.num_updates or (every > 0 and k % every == 0):
                # Both scores: a narrower std alone wins on sampled returns (docs/results/analysis_HalfCheetah-v5.md).
                ev = score(u.after.actor)
                if node_cfg.policy_dir and not stop.is_set():
                    write_policy(node_cfg.policy_dir, u.after.actor, stats, cfg.hidden, env_id=cfg.env_id, update=k,
                                 reward_model=reward.version, run_id=current[0].run_id,
                                 reward_sha256=current[0].sha256, return_mean=ev.sampled,
                                 mean_action_return=ev.mean_action, ppo=asdict(cfg), commit=commit)  # fmt: skip
            out.put(ObserverUpdate(k, u.env_steps, u.steps_per_second, reward.version, bc, u.losses, u.timings, ev))
    except Exception as e:
        out.put(RuntimeError(f"{type(e).__name__}: {e}"))
    out.put(None)
