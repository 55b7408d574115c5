"""The controls an observer's result is compared with (docs/results/table3.md): rewards that use the
same data as Algorithm 1 but not its inversion of the learner's improvements.

- ``zero_reward``: r = 0. PPO from the clone on it shows what the warm start and PPO's own drift do.
- ``clone_reward_model``: r = alpha_m ln pi_phi(a|s), Algorithm 1's step 3 alone (no consistency
  step). PPO on it sharpens the clone towards its mean action: Algorithm 1 has to beat this to show
  that inverting the improvements adds anything.
"""

from __future__ import annotations

import numpy as np
import torch

from lfl_nodes.core.policy_fits import BatchedGaussian
from lfl_nodes.core.reward_model import RewardFunction, RewardModelResult
from lfl_nodes.core.trajectory import Trajectory


def zero_reward(obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray | None = None) -> np.ndarray:
    return np.zeros(len(obs), np.float32)


def clone_reward_model(model: RewardModelResult, trajectories: list[Trajectory], alpha_m: float,
                       absorbing_quantile: float = -1.0) -> RewardModelResult:  # fmt: skip
    """``model`` with its reward replaced by alpha_m ln pi_phi(a|s) of its cloned policy, on the same
    normalisation; the absorbing state's reward set as Algorithm 1 sets it (the q-quantile of the
    reward over the observed pairs, q = ``absorbing_quantile``; < 0: 0)."""
    with torch.random.fork_rng(devices=[]):  # the network's (overwritten) init must not move the global RNG
        density = BatchedGaussian.from_actors([model.cloned_policy])
    state = {f"density.{k}": v.detach().clone() for k, v in density.state_dict().items()}
    a, hidden = model.architecture, density.mean.W[0].shape[2]  # the clone's width, whatever the reward's
    arch = {"kind": "gaussian_log_density", "obs_dim": a["obs_dim"], "act_dim": a["act_dim"], "hidden": hidden,
            "clip_obs": a["clip_obs"], "state_head": 0, "reward_scale": alpha_m, "absorbing_reward": 0.0}  # fmt: skip
    if absorbing_quantile >= 0:
        fn = RewardFunction(state, arch, model.norm)
        r = np.concatenate([fn(t.observations, t.actions) for t in trajectories])
        arch["absorbing_reward"] = float(torch.quantile(torch.as_tensor(r, dtype=torch.float64), absorbing_quantile))
    return RewardModelResult(
        reward_state=state,
        architecture=arch,
        cloned_policy=model.cloned_policy,
        obs_mean=model.obs_mean,
        obs_var=model.obs_var,
        obs_count=model.obs_count,
        policy_indices=list(model.policy_indices),
        losses={},
    )
