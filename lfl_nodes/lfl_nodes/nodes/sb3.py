"""A Stable-Baselines3 callback that lets an lfl observer watch an SB3 learner:

    from lfl_nodes.nodes.publish import TrajectoryPublisher
    from lfl_nodes.nodes.sb3 import LfLCallback

    model = PPO("MlpPolicy", env)
    model.learn(total_timesteps=1_000_000, callback=LfLCallback(TrajectoryPublisher(node), envs=[0]))

Each rollout is published as the steps of one policy: policy_index = the number of policy updates
before it (0 for the initial policy), one trajectory per chosen env. Observations are the raw ones
(un-normalised when a VecNormalize wraps the env, whose statistics travel beside them), next
observations the true ones (SB3's terminal_observation at an episode end), actions as sampled
(before clipping to the action space), terminated apart from truncated (TimeLimit.truncated).
On-policy algorithms only (PPO, A2C): an off-policy one (SAC, TD3) has no rollout per policy
update and is refused.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from lfl_nodes.nodes.publish import TrajectoryPublisher


class LfLCallback(BaseCallback):
    def __init__(self, publisher: TrajectoryPublisher, envs: list[int] | None = None, verbose: int = 0):
        super().__init__(verbose)
        self.publisher, self.envs = publisher, envs
        self.rollouts = 0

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
            self.publisher.publish(self.rollouts, obs[e], nxt[e], act[e], term[e], trunc[e], env_index=e, **self.stats)
        self.rollouts += 1
