"""The reward models the observer can learn, what a fit returns, and the runtime reward function
the observer's PPO calls: Algorithm 1's r(s, a) = ln pi_phi(a|s) [+ c(s)] (kind
``gaussian_log_density``) or its state-only R(s) (kind ``state_mlp``, sec. 4.3), and T-REX's
state-only ensemble (kind ``trex_state``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy_fits import BatchedGaussian, BatchedMLP


class RewardNet(nn.Module):
    """r(s, a) = ln pi_phi(a|s) [+ c(s)]: the reward model of steps 3-4, n members.
    ``residual``: minus ``residual_scale`` times a second, fixed log-density ``base`` (the
    initialisation's pi_phi): at 1, what step 4 changed; at alpha_m, what is left of r_phi beyond
    alpha_m ln pi_phi, the soft policy the inversion assumes."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: int, state_head: int = 0,
                 density: BatchedGaussian | None = None, residual: bool = False,
                 residual_scale: float = 1.0):  # fmt: skip
        super().__init__()
        self.density = density if density is not None else BatchedGaussian(n, obs_dim, act_dim, hidden)
        self.state = BatchedMLP(n, [obs_dim, state_head, 1], out_std=0.0) if state_head else None
        self.base = BatchedGaussian(n, obs_dim, act_dim, hidden).requires_grad_(False) if residual else None
        self.residual_scale = residual_scale

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        r = self.density.log_prob(obs, act)
        if self.base is not None:
            lp = self.base.log_prob(obs, act)
            r = r - (lp if self.residual_scale == 1.0 else self.residual_scale * lp)
        return r if self.state is None else r + self.state(obs)[..., 0]


class TrexNet(nn.Module):
    """A state-only reward: n tanh nets (two hidden layers); the reward is their mean. T-REX's
    ensemble, and with n = 1 Algorithm 1's R(s) (``out_std`` 0: it starts at 0)."""

    def __init__(self, n: int, obs_dim: int, hidden: int, out_std: float = 1.0):
        super().__init__()
        self.nets = BatchedMLP(n, [obs_dim, hidden, hidden, 1], out_std=out_std)

    def members(self, obs: torch.Tensor) -> torch.Tensor:
        """(n, B, d) -> (n, B): each member's reward on its own rows."""
        return self.nets(obs)[..., 0]

    def forward(self, obs: torch.Tensor, act: torch.Tensor | None = None) -> torch.Tensor:
        """(1, B, d) -> (1, B): the ensemble mean on the same rows."""
        n = self.nets.W[0].shape[0]
        return self.members(obs.expand(n, -1, -1)).mean(0, keepdim=True)


REWARD_KINDS = ("gaussian_log_density", "state_mlp", "trex_state")


MAX_WIDTH, MAX_ENSEMBLE = 4096, 64  # a header from the network is refused before it sizes an allocation


def _size(a: dict, key: str, low: int, high: int, default: int | None = None) -> int:
    v = a.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        raise ValueError(f"architecture {key} must be an int in [{low}, {high}], got {v!r}")
    return v


def reward_net(a: dict) -> nn.Module:
    """The (untrained) network of a reward architecture header (sizes checked first)."""
    if a.get("kind") in REWARD_KINDS:
        for key in ("obs_dim", "act_dim", "hidden"):
            _size(a, key, 1, MAX_WIDTH if key == "hidden" else 65536)
        _size(a, "state_head", 0, MAX_WIDTH, 0)
        _size(a, "ensemble", 1, MAX_ENSEMBLE, 1)
    if a.get("kind") == "gaussian_log_density":
        residual = a.get("residual", False)
        if not isinstance(residual, bool):
            raise ValueError(f"architecture residual must be true or false, got {residual!r}")
        scale = a.get("residual_scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale <= 10:
            raise ValueError(f"architecture residual_scale must be a number in (0, 10], got {scale!r}")
        return RewardNet(1, a["obs_dim"], a["act_dim"], a["hidden"], int(a.get("state_head", 0)), residual=residual,
                         residual_scale=float(scale))  # fmt: skip
    if a.get("kind") in ("trex_state", "state_mlp"):
        return TrexNet(int(a["ensemble"]), a["obs_dim"], a["hidden"])
    raise ValueError(f"unsupported reward architecture {a.get('kind')!r} (known: {', '.join(REWARD_KINDS)})")


@dataclass
class RewardModelResult:
    reward_state: dict[str, torch.Tensor]  # a reward_net(architecture) state dict (RewardNet or TrexNet)
    architecture: dict
    cloned_policy: dict[str, torch.Tensor]  # ppo.GaussianActor state dict of the fitted pi_K (pi_phi)
    obs_mean: np.ndarray  # normalisation of the reward model and the cloned policy (pi_K's)
    obs_var: np.ndarray
    obs_count: float
    policy_indices: list[int]
    losses: dict[str, float]
    seconds: dict[str, float] = field(default_factory=dict)
    # Mean of rho_k over D_k's successor states (terminal ones included), per improvement: what the
    # fitted policies say consecutive policies differ by (a regression output with one_sample).
    kl_per_update: list[float] = field(default_factory=list)

    @property
    def norm(self) -> RunningMeanStd:
        return RunningMeanStd.of(self.obs_mean, self.obs_var, self.obs_count)


class RewardFunction:
    """r(s, a) of a fitted model for the observer's PPO: raw observations in, (N,) rewards out,
    (net(s, a) - reward_offset) * reward_scale - absorbing_reward (header fields, default 0, 1, 0)."""

    def __init__(self, reward_state: dict[str, torch.Tensor], architecture: dict, norm: RunningMeanStd):
        a = architecture
        self.net = reward_net(a)
        self.net.load_state_dict(reward_state)
        if "clip_obs" not in a:  # the one scalar with no default: the observations' clip range
            raise ValueError("architecture has no clip_obs")
        for key in ("reward_offset", "reward_scale", "absorbing_reward", "clip_obs"):
            v = a.get(key, 1.0)  # JSON admits NaN, Infinity and strings where a finite number belongs
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"architecture {key} must be a finite number, got {v!r}")
        if not a["clip_obs"] > 0:
            raise ValueError(f"architecture clip_obs must be > 0, got {a['clip_obs']}")
        self.offset, self.scale = float(a.get("reward_offset", 0.0)), float(a.get("reward_scale", 1.0))
        if norm.mean.shape != (a["obs_dim"],):
            raise ValueError(f"normalisation of {norm.mean.shape[0]} dims for a reward of obs_dim {a['obs_dim']}")
        self.norm = norm
        self.clip = a["clip_obs"]
        # Living a step earns r - r_abs, and termination 0, which is the same objective as an absorbing
        # state paying r_abs forever: sum_{t<T} g^t r_t + g^T r_abs / (1 - g) = sum_{t<T} g^t (r_t - r_abs) + const.
        self.absorbing = float(a.get("absorbing_reward", 0.0))

    def __call__(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray | None = None) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(self.norm.normalize(obs, self.clip))[None]
            r = self.net(x, torch.as_tensor(act, dtype=torch.float32)[None])[0].numpy()
        if self.offset or self.scale != 1.0:
            r = (r - self.offset) * self.scale
        return r - self.absorbing if self.absorbing else r
