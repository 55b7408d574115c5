"""PPO for continuous control (spec sec. 5), CleanRL-style, as an importable generator.

Read top to bottom in the order it runs: rollout on N gymnasium vector envs (``_collect``),
GAE (``gae``), minibatch epochs (``_minibatch_epochs``); ``_train`` runs them once per update.
Differences from CleanRL, each for LfL:
- Observation normalisation statistics are frozen during a rollout and updated after it, so
  "policy k" is exactly (actor weights, statistics) and the observer can be told both.
- terminated and truncated are kept apart (same-step autoreset gives the true s'):
  bootstrap through truncation, never through termination.
- After each update the steps policy k produced on one designated env are yielded as a
  ``Trajectory`` (raw s, true s', the policy's sampled a): what the learner node publishes.
- ``reward_fn`` replaces the environment reward for learning (the observer trains on its
  recovered reward); the true return is still tracked, for evaluation only. It is called once per
  rollout on all its steps (one batched forward instead of num_steps small ones).
- Env stepping runs in ``env_workers`` processes (core/vector_env.py); the results are the same as
  with one in-process SyncVectorEnv. Each update's time is broken down in ``UpdateResult.timings``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.gaussian import gaussian_entropy, gaussian_log_prob
from lfl_nodes.core.normalization import ReturnScaler, RunningMeanStd
from lfl_nodes.core.policy import Agent, GaussianActor, PolicySnapshot, Scores, evaluate, layer, resolve_device
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.vector_env import ParallelVectorEnv, auto_workers, make_envs

# The policy class and its evaluation (they live in core/policy.py), importable from here too.
__all__ = ["Agent", "GaussianActor", "PPOConfig", "PolicySnapshot", "UpdateResult", "evaluate", "layer",
           "recorded_envs", "resolve_device", "train"]  # fmt: skip


@dataclass
class PPOConfig:
    """PPO settings; defaults are the paper's (sec. 6.2, OpenAI baselines' MuJoCo PPO)."""

    env_id: str = "HalfCheetah-v5"  # a Gymnasium MuJoCo id
    num_envs: int = 32  # parallel environments
    num_steps: int = 2048  # steps per env per update (32 x 2048 = 65,536 samples)
    num_updates: int = 40  # policy updates (the learner's run length)
    update_epochs: int = 10  # passes over the rollout per update
    num_minibatches: int = 32  # minibatches per epoch (65,536 / 32 = 2048 rows)
    learning_rate: float = 3e-4  # Adam, decayed linearly towards 0 over anneal_updates when anneal is on
    clip_coef: float = 0.2  # decayed linearly with the learning rate when anneal is on
    anneal: bool = True  # linear lr (and clip) decay
    # Updates the linear decay spans (0 = num_updates). A learner watched for only part of its run
    # keeps the schedule of its whole run: the authors' learner decays over 5M env steps (76 updates
    # of 65,536) and is observed at updates 30..40, half-way down; decaying to 0 at the last
    # observed update leaves consecutive observed policies nearly identical (KL 2-3e-4 per update on HalfCheetah).
    anneal_updates: int = 0
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95  # GAE lambda
    vf_coef: float = 0.5  # value-loss weight
    ent_coef: float = 0.0  # entropy bonus weight
    # Temperature of the soft (entropy-regularised) objective: PPO learns from r - soft_alpha ln pi(a|s),
    # the objective the recovered reward is defined under (spec sec. 2). 0 = the paper's PPO. On tasks
    # that terminate, the term is also a per-step bonus for staying alive (it is not in the absorbing
    # state's reward).
    soft_alpha: float = 0.0
    learn_std: bool = True  # False freezes ln std at its initial (e.g. the cloned) value
    # Updates at the start that fit the critic alone, the actor kept as it starts. An observer starts
    # from a cloned actor beside an untrained critic, whose first advantages are noise the clone
    # would follow. They count in num_updates (the same env steps). 0 = the paper's PPO.
    critic_warmup: int = 0
    init_log_std: float = 0.0  # the actor's ln std before the first update (not with an init_actor)
    max_grad_norm: float = 0.5  # gradient-norm clip
    hidden: int = 64  # two tanh layers, actor and critic
    norm_obs: bool = True  # running observation normalisation
    # Rewards divided by the running std of the discounted return, clipped at +-10 (SB3's VecNormalize,
    # on in OpenAI baselines' and CleanRL's MuJoCo PPO). Off by default: the paper names observation normalisation only.
    norm_reward: bool = False
    clip_obs: float = 10.0  # normalised observations are clipped to +-clip_obs
    record_env: int = 0  # the env whose steps are recorded for the observer (-1: none)
    # The envs whose steps are recorded for publishing: "all", or indices such as "0,3,5"
    # ("" = record_env alone). All 32 give the observer 32x the pairs per policy.
    publish_envs: str = ""
    seed: int = 0  # seeds torch, the envs and the sampling
    torch_threads: int = 0  # 0 = torch's default
    # Processes that step the envs (0 = one per core, at least 4 envs each; 1 = in this process).
    # Results do not depend on it.
    env_workers: int = 0
    # Where the minibatch updates run: cpu | cuda | auto (cuda when available). The rollout's
    # per-step forward stays on the CPU (32 rows: a GPU round trip costs more than the matmul).
    device: str = "cpu"

    def __post_init__(self):
        a, n = self.anneal_updates, self.num_updates
        if a < 0 or 0 < a < n:
            raise ValueError(f"anneal_updates must be 0 or at least num_updates ({n}), got {a}")
        check_range(self, "num_envs num_steps num_updates update_epochs num_minibatches hidden", 1)
        # Each minibatch's advantages are standardised: one row has no std (NaN), none crashes the learner.
        n = self.num_envs * self.num_steps
        mb = n // self.num_minibatches
        if mb < 2 or n % mb == 1:
            raise ValueError(f"num_envs * num_steps / num_minibatches = {n} / {self.num_minibatches} gives "
                             f"minibatches of {mb} rows{' and a last one of 1' if mb >= 2 else ''}: every "
                             f"minibatch needs at least 2 (fewer num_minibatches or more num_steps)")  # fmt: skip
        check_range(self, "init_log_std", -5, 2)  # std 0.007 .. 7.4: NaN or a typo such as -10 refused
        check_range(self, "learning_rate clip_coef max_grad_norm clip_obs", above=0)
        check_range(self, "gamma gae_lambda", 0, 1)
        check_range(self, "soft_alpha env_workers vf_coef ent_coef torch_threads seed", 0)
        check_range(self, "record_env", -1, self.num_envs - 1)  # -1: none
        check_range(self, "critic_warmup", 0, self.num_updates - 1)  # at least one actor update
        resolve_device(self.device)  # validates the name
        recorded_envs(self)  # validates publish_envs


def recorded_envs(cfg: PPOConfig) -> list[int]:
    """The env indices whose steps each update records, from publish_envs / record_env."""
    spec = cfg.publish_envs.strip()
    if not spec:
        return [cfg.record_env] if 0 <= cfg.record_env < cfg.num_envs else []
    if spec == "all":
        return list(range(cfg.num_envs))
    try:
        out = sorted({int(x) for x in spec.split(",")})
    except ValueError:
        raise ValueError(f"publish_envs must be all or comma-separated env indices, got {spec!r}") from None
    if out[0] < 0 or out[-1] >= cfg.num_envs:
        raise ValueError(f"publish_envs {spec!r}: indices must be in 0..{cfg.num_envs - 1}")
    return out


@dataclass
class UpdateResult:
    policy_index: int  # the policy that produced this rollout (0 = initial)
    trajectory: Trajectory | None  # its steps on the first recorded env
    policy: PolicySnapshot | None  # None from a learner whose weights are not ours (nodes/sb3.py)
    env_steps: int  # all envs, including this rollout
    episode_returns: list[float]  # true returns of episodes that ended in this rollout
    steps_per_second: float
    rollout_seconds: float
    update_seconds: float
    after: PolicySnapshot | None = None  # policy k + 1: the weights and statistics this update produced
    losses: dict[str, float] = field(default_factory=dict)
    # Seconds of this update by phase: env (stepping), policy (forward + sampling in the rollout),
    # reward (reward_fn), gae, update (minibatch epochs), other (copies, bookkeeping).
    timings: dict[str, float] = field(default_factory=dict)
    trajectories: list[Trajectory] = field(default_factory=list)  # one per recorded env (recorded_envs)
    evaluation: Scores | None = None  # fixed-seed scores of ``policy``, where the learner node asks for them


def train(
    cfg: PPOConfig,
    reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    init_actor: dict[str, torch.Tensor] | None = None,
    obs_norm: RunningMeanStd | None = None,
) -> Iterator[UpdateResult]:
    """Run PPO for ``cfg.num_updates`` updates, yielding after each.

    reward_fn(obs_raw (B, d), action (B, a), next_obs_raw (B, d)) -> (B,) replaces the env reward
    for learning; it is called once per rollout with its T * N steps.
    init_actor: actor state dict to start from. obs_norm: the statistics to use, frozen.
    """
    horizon = cfg.anneal_updates or cfg.num_updates  # >= num_updates (__post_init__)
    # The caller's thread count is restored at the end. Results are reproducible for a seed and a
    # thread count; the orthogonal initialisation (a QR) differs in the last bits between counts.
    threads = torch.get_num_threads()
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    envs = make_envs(cfg.env_id, cfg.num_envs, cfg.env_workers or auto_workers(cfg.num_envs))
    # One-thread updates (the env workers' runs) do the critic's half on a second thread.
    one_thread = isinstance(envs, ParallelVectorEnv) and (cfg.torch_threads or 1) == 1
    pool = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,)) if one_thread and \
        device.type == "cpu" else None  # fmt: skip
    try:
        yield from _train(cfg, envs, device, rng, horizon, reward_fn, init_actor, obs_norm, pool)
    finally:
        envs.close()
        if pool is not None:
            pool.shutdown()
        torch.set_num_threads(threads)


@dataclass
class _Rollout:
    """Policy k's T steps on each of the N envs, (T, N, ...) arrays; R is the env's reward."""

    S: np.ndarray
    S2: np.ndarray  # the true s' of each step (the final observation where an episode ended)
    A: np.ndarray
    R: np.ndarray
    TERM: np.ndarray
    TRUNC: np.ndarray
    LOGP: np.ndarray  # ln pi_k(a|s) of the sampled actions
    finished: list[float]  # true returns of the episodes that ended in it


def _collect(envs, actor, normalize, obs_raw, ep_true, T, timings) -> tuple[_Rollout, np.ndarray]:
    """Step the envs T times with ``actor``; returns the rollout and the next observations.
    ``ep_true`` (the running true return of each env) and ``timings`` are updated in place."""
    N = envs.num_envs
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    ro = _Rollout(np.zeros((T, N, obs_dim), np.float32), np.zeros((T, N, obs_dim), np.float32),
                  np.zeros((T, N, act_dim), np.float32), np.zeros((T, N), np.float32), np.zeros((T, N), bool),
                  np.zeros((T, N), bool), np.zeros((T, N), np.float32), [])  # fmt: skip
    std = actor.log_std.detach().exp()
    for t in range(T):
        ta = time.perf_counter()
        with torch.no_grad():
            mu = actor.mean(normalize(obs_raw))
            a = torch.normal(mu, std.expand_as(mu))  # what torch.distributions.Normal.sample draws
            ro.LOGP[t] = gaussian_log_prob(a, mu, actor.log_std).numpy()
        a = a.numpy()
        tb = time.perf_counter()
        next_raw, r, term, trunc, info = envs.step(np.clip(a, low, high))
        tc = time.perf_counter()
        done = term | trunc
        ro.S[t], ro.S2[t], ro.A[t], ro.TERM[t], ro.TRUNC[t], ro.R[t] = obs_raw, next_raw, a, term, trunc, r
        if done.any():
            ro.S2[t, done] = np.stack(info["final_obs"][done])
        ep_true += r
        for i in np.flatnonzero(done):
            ro.finished.append(float(ep_true[i]))
            ep_true[i] = 0.0
        obs_raw = next_raw
        timings["policy"] += tb - ta
        timings["env"] += tc - tb
    return ro, obs_raw


def gae(R, V, V2, term, trunc, gamma: float, lam: float) -> np.ndarray:
    """Generalised advantage estimates of a (T, N) rollout. V2 is the value of each step's own
    successor (the final observation where an episode ended), so a truncated step bootstraps from
    it and a terminated one does not; the sum over t stops at either."""
    delta = R + gamma * V2 * (~term) - V
    adv = np.zeros(R.shape, np.float32)
    last = np.zeros(R.shape[1], np.float32)
    carry = gamma * lam * ~(term | trunc)
    for t in reversed(range(R.shape[0])):
        last = delta[t] + carry[t] * last
        adv[t] = last
    return adv


def _minibatch_epochs(cfg, agent, opt, pool, batch, clip, warmup, gen, device) -> dict[str, float]:
    """cfg.update_epochs passes of clipped-surrogate and value minibatch steps over ``batch`` (flat
    obs, actions, ln pi_k, advantages, returns); the critic alone while ``warmup``. Returns the last
    minibatch's losses."""
    b_obs, b_act, b_logp, b_adv, b_ret = batch
    n = b_obs.shape[0]
    mb = n // cfg.num_minibatches
    stats = {}
    params = list(agent.parameters())

    def value_step(obs_mb: torch.Tensor, ret_mb: torch.Tensor) -> torch.Tensor:
        v_loss = 0.5 * ((agent.value(obs_mb) - ret_mb) ** 2).mean()
        (cfg.vf_coef * v_loss).backward()  # the critic's gradient of the summed loss, bit for bit
        return v_loss.detach()

    for _ in range(cfg.update_epochs):
        perm = torch.randperm(n, generator=gen).to(device)
        for start in range(0, n, mb):
            idx = perm[start : start + mb]
            obs_mb = b_obs[idx]
            opt.zero_grad(set_to_none=True)
            if warmup:  # the actor has no gradient, so Adam leaves it as it is
                v_loss = value_step(obs_mb, b_ret[idx])
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
                opt.step()
                continue
            # The actor and the critic share no parameter: on the CPU the critic's forward and
            # backward run on the second core while this thread does the actor's.
            critic = pool.submit(value_step, obs_mb, b_ret[idx]) if pool is not None else None
            mu = agent.actor.mean(obs_mb)
            logp = gaussian_log_prob(b_act[idx], mu, agent.actor.log_std)
            log_ratio = logp - b_logp[idx]
            ratio = log_ratio.exp()
            a_mb = b_adv[idx]
            a_mb = (a_mb - a_mb.mean()) / (a_mb.std() + 1e-8)
            pg = torch.max(-a_mb * ratio, -a_mb * ratio.clamp(1 - clip, 1 + clip)).mean()
            loss = pg
            if cfg.ent_coef:  # state-independent std: the entropy does not depend on the batch
                loss = loss - cfg.ent_coef * gaussian_entropy(agent.actor.log_std)
            loss.backward()
            v_loss = critic.result() if critic is not None else value_step(obs_mb, b_ret[idx])
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
            opt.step()
        if warmup:  # nan: no actor step (the metrics keep the same columns)
            stats = {"policy_loss": math.nan, "value_loss": v_loss.item(), "approx_kl": math.nan,
                     "clip_fraction": math.nan}  # fmt: skip
            continue
        with torch.no_grad():
            stats = {"policy_loss": pg.item(), "value_loss": v_loss.item(),
                     "approx_kl": ((ratio - 1) - log_ratio).mean().item(),
                     "clip_fraction": ((ratio - 1).abs() > clip).float().mean().item()}  # fmt: skip
    return stats


def _make_agent(cfg, obs_dim, act_dim, init_actor, device):
    """The agent (from ``init_actor`` if given), the rollout's actor and the optimiser."""
    agent = Agent(obs_dim, act_dim, cfg.hidden)
    if init_actor is not None:
        agent.actor.load_state_dict(init_actor)
    else:
        agent.actor.log_std.data.fill_(cfg.init_log_std)
    agent.actor.log_std.requires_grad_(cfg.learn_std)
    # The rollout's actor: the agent's own on CPU, else a CPU copy refreshed after each update.
    actor = agent.actor
    if device.type != "cpu":
        actor = copy.deepcopy(agent.actor)
        agent.to(device)
    # fused: one kernel for all parameters (about 5 % of the update phase here); the same maths.
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)
    return agent, actor, opt


def _snapshot(actor, norm: RunningMeanStd) -> PolicySnapshot:
    return PolicySnapshot(copy.deepcopy(actor.state_dict()), norm.mean.copy(), norm.var.copy(), float(norm.count))


def _rewards(cfg, ro: _Rollout, reward_fn, scale_rewards, timings: dict) -> np.ndarray:
    """The (T, N) rewards PPO learns from: the env's, or ``reward_fn``'s on (s, a, s'), less the
    soft objective's alpha ln pi(a|s), scaled by the return's running std."""
    T, N = ro.R.shape
    R = ro.R
    if reward_fn is not None:
        tr = time.perf_counter()
        flat = lambda x: x.reshape(T * N, -1)  # noqa: E731
        R = np.asarray(reward_fn(flat(ro.S), flat(ro.A), flat(ro.S2)), np.float32).reshape(T, N)
        timings["reward"] = time.perf_counter() - tr
    if cfg.soft_alpha:  # the soft objective's -alpha ln pi(a|s), once per rollout
        R -= cfg.soft_alpha * ro.LOGP
    if scale_rewards is not None:
        R = scale_rewards(R, ro.TERM | ro.TRUNC, source=getattr(reward_fn, "version", None))
    return R


def _train(cfg, envs, device, rng, horizon, reward_fn, init_actor, obs_norm, pool) -> Iterator[UpdateResult]:
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    agent, actor, opt = _make_agent(cfg, obs_dim, act_dim, init_actor, device)
    frozen = obs_norm is not None
    norm = RunningMeanStd.of(obs_norm.mean, obs_norm.var, obs_norm.count) if frozen else RunningMeanStd(obs_dim)

    def normalize(x: np.ndarray) -> torch.Tensor:
        if cfg.norm_obs:
            x = norm.normalize(x, cfg.clip_obs)
        return torch.as_tensor(x, dtype=torch.float32)

    record = recorded_envs(cfg)
    scale_rewards = ReturnScaler(cfg.num_envs, cfg.gamma) if cfg.norm_reward else None
    parallel = isinstance(envs, ParallelVectorEnv)
    # One thread was faster than two for the 2048-row minibatches here (4.3 vs 4.9 ms each).
    update_threads = cfg.torch_threads or 1
    T, N = cfg.num_steps, cfg.num_envs
    flat = lambda x: x.reshape(T * N, -1)  # noqa: E731
    obs_raw, _ = envs.reset(seed=[cfg.seed * 1000 + i for i in range(N)])
    ep_true = np.zeros(N)
    env_steps = 0
    for k in range(cfg.num_updates):
        frac = 1.0 - k / horizon if cfg.anneal else 1.0
        for g in opt.param_groups:
            g["lr"] = cfg.learning_rate * frac
        clip = cfg.clip_coef * frac
        snapshot = _snapshot(actor, norm)

        # ---- rollout with policy k ------------------------------------------------------------
        t0 = time.perf_counter()
        if parallel:  # torch's idle threads spin and take the env workers' cores (4x slower rollout)
            torch.set_num_threads(1)
        timings = {"env": 0.0, "policy": 0.0, "reward": 0.0}
        ro, obs_raw = _collect(envs, actor, normalize, obs_raw, ep_true, T, timings)
        env_steps += T * N
        R = _rewards(cfg, ro, reward_fn, scale_rewards, timings)
        rollout_s = time.perf_counter() - t0
        trajs = [Trajectory(ro.S[:, e].copy(), ro.S2[:, e].copy(), ro.A[:, e].copy(), ro.TERM[:, e].copy(),
                            ro.TRUNC[:, e].copy(), policy_index=k, env_index=e, obs_mean=snapshot.obs_mean,
                            obs_var=snapshot.obs_var, obs_count=snapshot.obs_count) for e in record]  # fmt: skip

        # ---- GAE: bootstrap through truncation, never through termination --------------------
        t1 = time.perf_counter()
        if parallel:
            torch.set_num_threads(update_threads)
        b_obs = normalize(flat(ro.S)).to(device)
        with torch.no_grad():
            V = agent.value(b_obs).cpu().numpy().reshape(T, N)
            V2 = agent.value(normalize(flat(ro.S2)).to(device)).cpu().numpy().reshape(T, N)
        adv = gae(R, V, V2, ro.TERM, ro.TRUNC, cfg.gamma, cfg.gae_lambda)
        t2 = time.perf_counter()
        timings["gae"] = t2 - t1

        # ---- minibatch epochs ----------------------------------------------------------------
        b_act = torch.as_tensor(flat(ro.A)).to(device)
        b_logp, b_adv, b_ret = (torch.as_tensor(x.reshape(-1)).to(device) for x in (ro.LOGP, adv, adv + V))
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        stats = _minibatch_epochs(cfg, agent, opt, pool, (b_obs, b_act, b_logp, b_adv, b_ret), clip,
                                  k < cfg.critic_warmup, gen, device)  # fmt: skip
        stats["entropy"] = float(gaussian_entropy(agent.actor.log_std.detach()))
        if scale_rewards is not None:  # the learned values are in units of this std of the return
            stats["reward_std"] = scale_rewards.std
        if device.type != "cpu":
            actor.load_state_dict({k: v.cpu() for k, v in agent.actor.state_dict().items()})
        timings["update"] = time.perf_counter() - t2
        if cfg.norm_obs and not frozen:
            norm.update(flat(ro.S))
        update_s = time.perf_counter() - t1
        timings["other"] = rollout_s + update_s - sum(timings.values())
        yield UpdateResult(
            policy_index=k, trajectory=trajs[0] if trajs else None, trajectories=trajs, policy=snapshot,
            env_steps=env_steps, episode_returns=ro.finished,
            steps_per_second=T * N / (rollout_s + update_s), rollout_seconds=rollout_s, update_seconds=update_s,
            after=_snapshot(actor, norm), losses=stats, timings=timings,
        )  # fmt: skip
