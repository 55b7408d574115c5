"""A Stable-Baselines3 callback that lets an lfl observer watch an SB3 learner:

    from lfl_nodes.nodes.publish import TrajectoryPublisher
    from lfl_nodes.nodes.sb3 import LfLCallback

    model = PPO("MlpPolicy", env)
    model.learn(total_timesteps=1_000_000, callback=LfLCallback(TrajectoryPublisher(node), envs=[0]))

Each rollout is published as the steps of one policy: policy_index = the number of policy updates
before it (0 for the initial policy; counted from the model's timesteps, so a ``learn`` that
continues, ``reset_num_timesteps=False``, continues the count), one trajectory per chosen env.
Observations are the raw ones (un-normalised when a VecNormalize wraps the env, whose statistics
travel beside them), next observations the true ones (SB3's terminal_observation at an episode
end; VecNormalize keeps only its normalised copy, so there s' is un-normalised from it: exact to
float rounding, but an entry clipped at clip_obs stays clipped), actions as sampled (before
clipping to the action space), terminated apart from truncated (TimeLimit.truncated).
On-policy algorithms only (PPO, A2C): an off-policy one (SAC, TD3) has no rollout per policy
update and is refused.

``sb3_worker`` is the learner node's ``backend: sb3``: SB3's PPO with SB3's own defaults (not the
paper's) on one env, in the node's child process, each rollout handed to the node as ours are.
"""

from __future__ import annotations

import math
import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from lfl_nodes.core.policy import Scores
from lfl_nodes.core.ppo import UpdateResult
from lfl_nodes.nodes.learner import UpdateProgress
from lfl_nodes.nodes.publish import TrajectoryPublisher, steps_to_trajectory


class LfLCallback(BaseCallback):
    def __init__(self, publisher: TrajectoryPublisher, envs: list[int] | None = None, verbose: int = 0):
        super().__init__(verbose)
        self.publisher, self.envs = publisher, envs

    def _init_callback(self) -> None:
        if not isinstance(self.model, OnPolicyAlgorithm):
            raise TypeError(f"LfLCallback needs an on-policy SB3 algorithm (PPO, A2C); {type(self.model).__name__} "
                            "updates its policy between single steps: there is no trajectory per policy")  # fmt: skip
        n = self.training_env.num_envs
        self.envs = list(range(n)) if self.envs is None else self.envs
        if any(not 0 <= e < n for e in self.envs):
            raise ValueError(f"envs {self.envs}: the training env has {n}")
        self.vecnorm = self.model.get_vec_normalize_env()

    def _raw(self, obs: np.ndarray) -> np.ndarray:
        return self.vecnorm.unnormalize_obs(obs) if self.vecnorm is not None else obs

    def _on_rollout_start(self) -> None:
        # One train() call per rollout of n_steps x n_envs steps: the updates before this rollout.
        self.policy_index = self.model.num_timesteps // (self.model.n_steps * self.training_env.num_envs)
        last = self.vecnorm.get_original_obs() if self.vecnorm is not None else self.model._last_obs
        self.prev = np.array(last, np.float32).reshape(self.training_env.num_envs, -1)
        self.steps: list[tuple] = []
        # The statistics the policy starts the rollout with (VecNormalize updates them as it goes).
        rms = getattr(self.vecnorm, "obs_rms", None)
        self.stats = {} if rms is None else {"obs_mean": rms.mean.copy(), "obs_var": rms.var.copy(),
                                             "obs_count": float(rms.count)}  # fmt: skip

    def _on_step(self) -> bool:
        new = self.vecnorm.get_original_obs() if self.vecnorm is not None else self.locals["new_obs"]
        new = np.array(new, np.float32).reshape(self.training_env.num_envs, -1)
        nxt = new.copy()
        dones, infos = self.locals["dones"], self.locals["infos"]
        truncated = np.zeros(len(dones), bool)
        for i, (done, info) in enumerate(zip(dones, infos, strict=True)):
            if done:  # the env was reset: the true s' is the terminal observation
                nxt[i] = np.asarray(self._raw(info["terminal_observation"]), np.float32).reshape(-1)
                truncated[i] = bool(info.get("TimeLimit.truncated", False))
        actions = np.asarray(self.locals["actions"], np.float32).reshape(len(dones), -1)
        self.steps.append((self.prev, nxt, actions, np.asarray(dones, bool) & ~truncated, truncated))
        self.prev = new
        return True

    def _on_rollout_end(self) -> None:
        obs, nxt, act, term, trunc = (np.stack(x, 1) for x in zip(*self.steps, strict=True))  # (envs, T, ...)
        for e in self.envs:
            self.publisher.publish(self.policy_index, obs[e], nxt[e], act[e], term[e], trunc[e], env_index=e,
                                   **self.stats)  # fmt: skip


class _Collect:
    """A TrajectoryPublisher stand-in that keeps what it is given (the worker sends it on)."""

    def __init__(self):
        self.trajectories = []

    def publish(self, *steps, **kw) -> None:  # TrajectoryPublisher.publish's arguments
        self.trajectories.append(steps_to_trajectory(*steps, **kw))


def sb3_score(model, env_id: str, episodes: int, seed: int, deterministic: bool = False) -> tuple[float, float]:
    """Mean and std of the true return of ``model``'s sampled (or, ``deterministic``, mean) actions on
    episodes seeded seed, seed + 1, ..."""
    env = gym.make(env_id)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, r, term, trunc, _ = env.step(action)
            total, done = total + float(r), term or trunc
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


class _WorkerCallback(LfLCallback):
    def __init__(self, out, publish_from: int, publish_every: int, eval_episodes: int, eval_seed: int, env_id: str):
        super().__init__(_Collect(), envs=[0])
        self.out, self.publish_from, self.publish_every = out, publish_from, publish_every
        self.eval_episodes, self.eval_seed, self.env_id = eval_episodes, eval_seed, env_id
        self.t0 = time.perf_counter()

    def _on_rollout_end(self) -> None:
        k = self.policy_index
        super()._on_rollout_end()  # the rollout's steps, as LfLCallback publishes them
        trajs, self.publisher.trajectories = self.publisher.trajectories, []
        rate = self.num_timesteps / max(time.perf_counter() - self.t0, 1e-9)
        returns = [float(e["r"]) for e in self.model.ep_info_buffer]
        if k < self.publish_from or (k - self.publish_from) % self.publish_every:
            self.out.put(UpdateProgress(k, self.num_timesteps, rate, float(np.mean(returns)) if returns else math.nan,
                                        {}, {}))  # fmt: skip
            return
        step = UpdateResult(policy_index=k, trajectory=trajs[0], policy=None, env_steps=self.num_timesteps,
                            episode_returns=returns, steps_per_second=rate, rollout_seconds=0.0, update_seconds=0.0,
                            trajectories=trajs)  # fmt: skip
        if self.eval_episodes > 0:  # both modes, as the project's learner
            args = (self.model, self.env_id, self.eval_episodes, self.eval_seed)
            step.evaluation = Scores(*sb3_score(*args), sb3_score(*args, deterministic=True)[0])
        self.out.put(step)


def sb3_worker(cfg, publish_from: int, eval_episodes: int, eval_seed: int, out, publish_every: int = 1) -> None:
    """The learner node's SB3 backend in a child process: ``PPO("MlpPolicy", env)`` with SB3's defaults
    on ``cfg.env_id`` (one env, ``cfg.seed``) for ``cfg.num_updates`` rollouts; each rollout to be
    published (with its evaluation) goes to ``out``; None marks the end, an exception a failure."""
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.logger import Logger

        env = make_vec_env(cfg.env_id, n_envs=1, seed=cfg.seed)
        model = PPO("MlpPolicy", env, seed=cfg.seed, verbose=0)
        model.set_logger(Logger(None, []))  # SB3's default logger makes an empty /tmp/SB3-<date> folder per run
        cb = _WorkerCallback(out, publish_from, publish_every, eval_episodes, eval_seed, cfg.env_id)
        model.learn(total_timesteps=cfg.num_updates * model.n_steps * env.num_envs, callback=cb)
    except Exception as e:
        out.put(RuntimeError(f"{type(e).__name__}: {e}"))
    out.put(None)
