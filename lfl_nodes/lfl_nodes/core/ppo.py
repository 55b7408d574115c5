"""PPO for continuous control (spec sec. 5), CleanRL-style, as an importable generator.

Read top to bottom in the order it runs: rollout on N gymnasium vector envs, GAE, minibatch
epochs. Differences from CleanRL, each for LfL:
- Observation normalisation statistics are frozen during a rollout and updated after it, so
  "policy k" is exactly (actor weights, statistics) and the observer can be told both.
- terminated and truncated are kept apart (same-step autoreset gives the true s'):
  bootstrap through truncation, never through termination.
- After each update the steps policy k produced on one designated env are yielded as a
  ``Trajectory`` (raw s, true s', the policy's sampled a): what the learner node publishes.
- ``reward_fn`` replaces the environment reward for learning (the observer trains on its
  recovered reward); the true return is still tracked, for evaluation only.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from torch import nn

from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.trajectory import Trajectory


@dataclass
class PPOConfig:
    """PPO settings; defaults are the paper's (sec. 6.2, OpenAI baselines' MuJoCo PPO)."""

    env_id: str = "HalfCheetah-v5"
    num_envs: int = 32  # parallel environments
    num_steps: int = 2048  # steps per env per update (32 x 2048 = 65,536 samples)
    num_updates: int = 40  # policy updates (the learner's run length)
    update_epochs: int = 10
    num_minibatches: int = 32
    learning_rate: float = 3e-4  # Adam, decayed linearly towards 0 over anneal_updates when anneal is on
    clip_coef: float = 0.2  # decayed linearly with the learning rate when anneal is on
    anneal: bool = True
    # Updates the linear decay spans (0 = num_updates). A learner watched for only part of its run
    # keeps the schedule of its whole run: the authors' learner decays over 5M env steps (76 updates
    # of 65,536) and is observed at updates 30..40, half-way down; decaying to 0 at the last
    # observed update leaves consecutive observed policies nearly identical (KL 2-3e-4 per update on HalfCheetah).
    anneal_updates: int = 0
    gamma: float = 0.99
    gae_lambda: float = 0.95
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    # Temperature of the soft (entropy-regularised) objective: PPO learns from r - soft_alpha ln pi(a|s),
    # the objective the recovered reward is defined under (spec sec. 2). 0 = the paper's PPO. On tasks
    # that terminate, the term is also a per-step bonus for staying alive (it is not in the absorbing
    # state's reward).
    soft_alpha: float = 0.0
    learn_std: bool = True  # False freezes ln std at its initial (e.g. the cloned) value
    max_grad_norm: float = 0.5
    hidden: int = 64  # two tanh layers, actor and critic
    norm_obs: bool = True  # running observation normalisation
    clip_obs: float = 10.0
    record_env: int = 0  # the env whose steps are recorded for the observer (-1: none)
    seed: int = 0
    torch_threads: int = 0  # 0 = torch's default

    def __post_init__(self):
        if self.soft_alpha < 0:
            raise ValueError(f"soft_alpha must be >= 0, got {self.soft_alpha}")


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
        return self.dist(obs).log_prob(act).sum(-1)


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.actor = GaussianActor(obs_dim, act_dim, hidden)
        self.critic = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
                                    layer(hidden, 1, 1.0))  # fmt: skip

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


@dataclass
class PolicySnapshot:
    """Policy k as the observer must see it: actor weights and the normalisation in force."""

    actor: dict[str, torch.Tensor]
    obs_mean: np.ndarray
    obs_var: np.ndarray
    obs_count: float


@dataclass
class UpdateResult:
    policy_index: int  # the policy that produced this rollout (0 = initial)
    trajectory: Trajectory | None  # its steps on ``record_env``
    policy: PolicySnapshot
    env_steps: int  # all envs, including this rollout
    episode_returns: list[float]  # true returns of episodes that ended in this rollout
    steps_per_second: float
    rollout_seconds: float
    update_seconds: float
    after: PolicySnapshot | None = None  # policy k + 1: the weights and statistics this update produced
    losses: dict[str, float] = field(default_factory=dict)


def make_envs(env_id: str, n: int) -> gym.vector.VectorEnv:
    # Same-step autoreset: the step that ends an episode returns the true s' in info["final_obs"].
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})  # fmt: skip


def train(
    cfg: PPOConfig,
    reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    init_actor: dict[str, torch.Tensor] | None = None,
    obs_stats: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> Iterator[UpdateResult]:
    """Run PPO for ``cfg.num_updates`` updates, yielding after each.

    reward_fn(obs_raw, action, next_obs_raw) -> (N,) replaces the env reward for learning.
    init_actor: actor state dict to start from. obs_stats: (mean, var, count) to use, frozen.
    """
    horizon = cfg.anneal_updates or cfg.num_updates
    if horizon < cfg.num_updates:
        raise ValueError(f"anneal_updates ({cfg.anneal_updates}) must be 0 or at least num_updates ({cfg.num_updates})")
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    envs = make_envs(cfg.env_id, cfg.num_envs)
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    agent = Agent(obs_dim, act_dim, cfg.hidden)
    if init_actor is not None:
        agent.actor.load_state_dict(init_actor)
    agent.actor.log_std.requires_grad_(cfg.learn_std)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5)
    norm = RunningMeanStd(obs_dim)
    frozen = obs_stats is not None
    if frozen:
        norm.mean, norm.var, norm.count = (np.asarray(obs_stats[0], np.float64), np.asarray(obs_stats[1], np.float64),
                                           float(obs_stats[2]))  # fmt: skip

    def normalize(x: np.ndarray) -> torch.Tensor:
        if cfg.norm_obs:
            x = norm.normalize(x, cfg.clip_obs)
        return torch.as_tensor(x, dtype=torch.float32)

    T, N = cfg.num_steps, cfg.num_envs
    obs_raw, _ = envs.reset(seed=[cfg.seed * 1000 + i for i in range(N)])
    ep_true = np.zeros(N)
    env_steps = 0
    for k in range(cfg.num_updates):
        frac = 1.0 - k / horizon if cfg.anneal else 1.0
        for g in opt.param_groups:
            g["lr"] = cfg.learning_rate * frac
        clip = cfg.clip_coef * frac
        snapshot = PolicySnapshot(copy.deepcopy(agent.actor.state_dict()), norm.mean.copy(), norm.var.copy(),
                                  float(norm.count))  # fmt: skip

        # ---- rollout with policy k ------------------------------------------------------------
        t0 = time.perf_counter()
        S = np.zeros((T, N, obs_dim), np.float32)
        S2 = np.zeros((T, N, obs_dim), np.float32)
        A = np.zeros((T, N, act_dim), np.float32)
        R = np.zeros((T, N), np.float32)
        TERM = np.zeros((T, N), bool)
        TRUNC = np.zeros((T, N), bool)
        LOGP = np.zeros((T, N), np.float32)
        finished: list[float] = []
        for t in range(T):
            with torch.no_grad():
                dist = agent.actor.dist(normalize(obs_raw))
                a = dist.sample()
                LOGP[t] = dist.log_prob(a).sum(-1).numpy()
            a = a.numpy()
            next_raw, r, term, trunc, info = envs.step(np.clip(a, low, high))
            done = term | trunc
            real_next = next_raw.copy()
            if done.any():
                real_next[done] = np.stack(info["final_obs"][done])
            S[t], S2[t], A[t], TERM[t], TRUNC[t] = obs_raw, real_next, a, term, trunc
            R[t] = r if reward_fn is None else reward_fn(obs_raw, a, real_next)
            ep_true += r
            for i in np.flatnonzero(done):
                finished.append(float(ep_true[i]))
                ep_true[i] = 0.0
            obs_raw = next_raw
        env_steps += T * N
        if cfg.soft_alpha:  # the soft objective's -alpha ln pi(a|s), once per rollout
            R -= cfg.soft_alpha * LOGP
        rollout_s = time.perf_counter() - t0

        traj = None
        if 0 <= cfg.record_env < N:
            e = cfg.record_env
            traj = Trajectory(S[:, e].copy(), S2[:, e].copy(), A[:, e].copy(), TERM[:, e].copy(), TRUNC[:, e].copy(),
                              policy_index=k, env_index=e, obs_mean=snapshot.obs_mean, obs_var=snapshot.obs_var,
                              obs_count=snapshot.obs_count)  # fmt: skip

        # ---- GAE: bootstrap through truncation, never through termination --------------------
        t1 = time.perf_counter()
        with torch.no_grad():
            flat = lambda x: x.reshape(T * N, -1)  # noqa: E731
            V = agent.value(normalize(flat(S))).numpy().reshape(T, N)
            V2 = agent.value(normalize(flat(S2))).numpy().reshape(T, N)
        delta = R + cfg.gamma * V2 * (~TERM) - V
        adv = np.zeros((T, N), np.float32)
        last = np.zeros(N, np.float32)
        for t in reversed(range(T)):
            last = delta[t] + cfg.gamma * cfg.gae_lambda * (~(TERM[t] | TRUNC[t])) * last
            adv[t] = last
        ret = adv + V

        # ---- minibatch epochs ----------------------------------------------------------------
        b_obs = normalize(flat(S))
        b_act = torch.as_tensor(flat(A))
        b_logp, b_adv, b_ret = (torch.as_tensor(x.reshape(-1)) for x in (LOGP, adv, ret))
        batch = T * N
        mb = batch // cfg.num_minibatches
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "approx_kl": 0.0}
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(batch, generator=gen)
            for start in range(0, batch, mb):
                idx = perm[start : start + mb]
                dist = agent.actor.dist(b_obs[idx])
                logp = dist.log_prob(b_act[idx]).sum(-1)
                ratio = (logp - b_logp[idx]).exp()
                a_mb = b_adv[idx]
                a_mb = (a_mb - a_mb.mean()) / (a_mb.std() + 1e-8)
                pg = torch.max(-a_mb * ratio, -a_mb * ratio.clamp(1 - clip, 1 + clip)).mean()
                v_loss = 0.5 * ((agent.value(b_obs[idx]) - b_ret[idx]) ** 2).mean()
                ent = dist.entropy().sum(-1).mean()
                loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                opt.step()
            stats["policy_loss"], stats["value_loss"] = pg.item(), v_loss.item()
            stats["approx_kl"] = ((ratio - 1) - (logp - b_logp[idx])).mean().item()
        if cfg.norm_obs and not frozen:
            norm.update(flat(S))
        update_s = time.perf_counter() - t1
        after = PolicySnapshot(copy.deepcopy(agent.actor.state_dict()), norm.mean.copy(), norm.var.copy(),
                               float(norm.count))  # fmt: skip
        yield UpdateResult(
            policy_index=k, trajectory=traj, policy=snapshot, env_steps=env_steps, episode_returns=finished,
            steps_per_second=T * N / (rollout_s + update_s), rollout_seconds=rollout_s, update_seconds=update_s,
            after=after, losses=stats,
        )  # fmt: skip
    envs.close()


def evaluate(
    actor_state: dict[str, torch.Tensor],
    obs_stats: tuple[np.ndarray, np.ndarray, float] | None,
    env_id: str,
    episodes: int = 10,
    seed: int = 10_000,
    hidden: int = 64,
    clip_obs: float = 10.0,
    deterministic: bool = False,
) -> tuple[float, float]:
    """Mean and std of the TRUE episodic return over ``episodes`` episodes with seeds
    seed, seed + 1, ... (the same set for every policy compared)."""
    envs = make_envs(env_id, episodes)
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    # Built under a forked RNG: its (overwritten) initialisation must not advance the global torch
    # RNG, or evaluating a policy mid-run would change the training run that follows.
    with torch.random.fork_rng(devices=[]):
        actor = GaussianActor(obs_dim, act_dim, hidden)
    actor.load_state_dict(actor_state)
    norm = RunningMeanStd(obs_dim)
    if obs_stats is not None:
        norm.mean, norm.var, norm.count = np.asarray(obs_stats[0]), np.asarray(obs_stats[1]), float(obs_stats[2])
    gen = torch.Generator().manual_seed(seed)
    obs, _ = envs.reset(seed=[seed + i for i in range(episodes)])
    total = np.zeros(episodes)
    active = np.ones(episodes, bool)
    while active.any():
        with torch.no_grad():
            x = torch.as_tensor(norm.normalize(obs, clip_obs) if obs_stats is not None else obs, dtype=torch.float32)
            d = actor.dist(x)
            a = d.mean if deterministic else d.mean + d.stddev * torch.randn(d.mean.shape, generator=gen)
        obs, r, term, trunc, _ = envs.step(np.clip(a.numpy(), low, high))
        total += r * active
        active &= ~(term | trunc)
    envs.close()
    return float(total.mean()), float(total.std())
