"""The learner's policy class (a tanh MLP Gaussian with a state-independent std, and its critic),
a policy as the observer sees it (weights + normalisation), and its true-return evaluation.
Shared by PPO, Algorithm 1 and the nodes."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from lfl_nodes.core.gaussian import gaussian_log_prob
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.vector_env import make_envs


def resolve_device(name: str) -> torch.device:
    """auto | cpu | cuda -> a torch device; cuda on a machine without one is an error, not a fallback."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device cuda requested but torch sees no CUDA device (use cpu or auto)")
        return torch.device("cuda")
    raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")


def layer(i: int, o: int, std: float = np.sqrt(2)) -> nn.Linear:
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class GaussianActor(nn.Module):
    """Gaussian policy: tanh MLP mean, state-independent log std. Shared by PPO and Algorithm 1."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.mean = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
                                  layer(hidden, act_dim, 0.01))  # fmt: skip
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mu = self.mean(obs)
        return torch.distributions.Normal(mu, self.log_std.expand_as(mu).exp())

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(act, self.mean(obs), self.log_std)


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.actor = GaussianActor(obs_dim, act_dim, hidden)
        self.critic = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
                                    layer(hidden, 1, 1.0))  # fmt: skip

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


def load_actor(state: dict[str, torch.Tensor], obs_dim: int, act_dim: int, hidden: int = 64) -> GaussianActor:
    """A GaussianActor holding ``state`` (load_state_dict's errors as they are). Built under a
    forked RNG: its overwritten initialisation must not advance the global torch RNG, or loading a
    policy mid-run would change the training run that follows."""
    with torch.random.fork_rng(devices=[]):
        actor = GaussianActor(obs_dim, act_dim, hidden)
    actor.load_state_dict(state)
    return actor


@dataclass
class PolicySnapshot:
    """Policy k as the observer must see it: actor weights and the normalisation in force."""

    actor: dict[str, torch.Tensor]
    obs_mean: np.ndarray
    obs_var: np.ndarray
    obs_count: float

    @property
    def norm(self) -> RunningMeanStd:
        return RunningMeanStd.of(self.obs_mean, self.obs_var, self.obs_count)


def evaluate(
    actor_state: dict[str, torch.Tensor],
    norm: RunningMeanStd | None,
    env_id: str,
    episodes: int = 10,
    seed: int = 10_000,
    hidden: int = 64,
    clip_obs: float = 10.0,
    deterministic: bool = False,
) -> tuple[float, float]:
    """Mean and std of the TRUE episodic return over ``episodes`` episodes with seeds
    seed, seed + 1, ... (the same set for every policy compared)."""
    total, _ = run_episodes(actor_state, norm, env_id, episodes, seed, hidden, clip_obs, deterministic)
    return float(total.mean()), float(total.std())


@dataclass(frozen=True)
class Scores:
    """A policy's true return on the fixed evaluation episodes, in both modes (plain floats: it
    crosses processes)."""

    sampled: float  # mean over the episodes, on sampled actions
    sampled_std: float
    mean_action: float  # mean over the same episodes, acting on the mean action


def evaluate_both(actor_state, norm: RunningMeanStd | None, env_id: str, episodes: int = 10, seed: int = 10_000,
                  hidden: int = 64, clip_obs: float = 10.0) -> Scores:  # fmt: skip
    """evaluate() on sampled actions and on the mean action: the numbers of two evaluate() calls,
    from one vector env of 2 x episodes."""
    totals, _ = _episodes(actor_state, norm, env_id, episodes, seed, hidden, clip_obs, (False, True), False)
    sampled, mean_action = totals
    return Scores(float(sampled.mean()), float(sampled.std()), float(mean_action.mean()))


def run_episodes(actor_state, norm: RunningMeanStd | None, env_id: str, episodes: int = 10, seed: int = 10_000,
                 hidden: int = 64, clip_obs: float = 10.0, deterministic: bool = False, record: bool = False
                 ) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:  # fmt: skip
    """True returns of ``episodes`` episodes (seeds seed, seed + 1, ...) and, with ``record``, each
    episode's steps: observations, next_observations, actions (as sampled, before the env's clip,
    as the learner records them), rewards (true), terminated (whether it ended by termination).
    ``norm``: the statistics the policy acts on (None: raw observations)."""
    totals, out = _episodes(actor_state, norm, env_id, episodes, seed, hidden, clip_obs, (deterministic,), record)
    return totals[0], out


def _episodes(actor_state, norm, env_id, episodes, seed, hidden, clip_obs, modes: tuple[bool, ...], record: bool):
    """The same episodes once per mode (True: the mean action), all modes in one vector env. Each
    mode's rows get their own forward pass and noise generator, so a mode's returns do not depend
    on which other modes run beside it."""
    E = episodes
    envs = make_envs(env_id, E * len(modes), 1)
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    actor = load_actor(actor_state, obs_dim, act_dim, hidden)
    gens = [torch.Generator().manual_seed(seed) for _ in modes]
    obs, _ = envs.reset(seed=[seed + i for i in range(E)] * len(modes))
    total = np.zeros(E * len(modes))
    active = np.ones(E * len(modes), bool)
    steps = [[] for _ in range(E)]
    while active.any():
        parts = []
        with torch.no_grad():
            for m, (deterministic, gen) in enumerate(zip(modes, gens, strict=True)):
                o = obs[m * E : (m + 1) * E]
                d = actor.dist(torch.as_tensor(norm.normalize(o, clip_obs) if norm is not None else o,
                                               dtype=torch.float32))  # fmt: skip
                a = d.mean if deterministic else d.mean + d.stddev * torch.randn(d.mean.shape, generator=gen)
                parts.append(a.numpy())
        a = np.concatenate(parts)
        next_obs, r, term, trunc, info = envs.step(np.clip(a, low, high))
        total += r * active
        if record:
            # The vector env resets a finished env at once: the true s' of its last step is in info.
            final = info.get("final_obs", info.get("final_observation"))
            for i in np.flatnonzero(active[:E]):
                s2 = final[i] if (term[i] or trunc[i]) and final is not None else next_obs[i]
                steps[i].append((obs[i], s2, a[i], r[i], term[i]))
        active &= ~(term | trunc)
        obs = next_obs
    envs.close()
    out = []
    for ep in steps if record else []:
        o, o2, act, rew, te = (np.asarray(x) for x in zip(*ep, strict=True))
        out.append({"observations": o.astype(np.float32), "next_observations": o2.astype(np.float32),
                    "actions": act.astype(np.float32), "rewards": rew.astype(np.float64),
                    "terminated": bool(te[-1])})  # fmt: skip
    return [total[m * E : (m + 1) * E] for m in range(len(modes))], out


def zero_action_return(env_id: str, episodes: int, seed: int) -> float:
    """Mean true return of the all-zero action on episodes seeded seed, seed + 1, ..."""
    env, total = gym.make(env_id), []
    zero = np.zeros(env.action_space.shape, env.action_space.dtype)
    for i in range(episodes):
        env.reset(seed=seed + i)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(zero)
            ret, done = ret + float(r), term or trunc
        total.append(ret)
    env.close()
    return float(np.mean(total))
