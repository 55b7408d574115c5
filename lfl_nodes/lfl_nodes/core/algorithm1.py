"""Algorithm 1 with neural networks (spec sec. 3): trajectories of K + 1 consecutive policies in,
a reward model and the cloned last policy out.

1. policies: pi_k fitted to D_k by maximum likelihood + lambda * entropy, one Gaussian 64-64 tanh
   network per k (the learner's own policy class, on observations normalised with the statistics
   that policy ran with). All K + 1 are trained at once as one batched network: each member has
   its own weights (no aliasing: the authors' code saved K references to one tensor set).
   ``policy_model="drift"``: one network pi(a | s, t) on all D_k instead, policy k = its value at t_k.
   ``fit_reward(policies=...)``: the learner's real policies instead (a reference, not an observer).
2. divergences rho_k(s') = KL(pi_k(.|s') || pi_{k+1}(.|s')): closed form between the fitted
   Gaussians by default; ``kl_target="one_sample"`` regresses a 128-tanh network on
   ln pi_k(a|s) - ln pi_{k+1}(a|s) over D_k, as the paper does where densities are unknown.
3. reward initialisation: r_phi(s, a) = ln pi_phi(a|s), pi_phi fitted by likelihood on D_K
   (or on the last ``clone_window``; with the drift model, pi_phi is its policy K).
4. consistency: minimise over phi and one shaping network f_psi_k per improvement
     sum_k mean_{(s,a,s') in D_k} (alpha_m [ln pi_{k+1}(a|s) + gamma rho_k(s')] - r_phi(s,a)
                                    - f_k(s) + gamma f_k(s'))^2,
   with rho_k(s') and f_k(s') taken as 0 where s' is terminal (absorbing).
Shapes are asserted at each step (the authors' code broadcast (B,) against (B, 1)).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lfl_nodes.core.gaussian import gaussian_kl, gaussian_log_prob
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.trajectory import Trajectory


@dataclass
class Algorithm1Config:
    """Neural Algorithm 1 settings; defaults are the paper's (sec. 6.2)."""

    alpha_m: float = 0.7  # the observer's model temperature
    gamma: float = 0.99
    learning_rate: float = 1e-3  # Adam, full batches
    entropy_coef: float = 0.01  # lambda of the policy fits
    policy_steps: int = 1000  # the paper's text (its code: 3000)
    # How the K + 1 policies of step 1 are modelled. "independent": one network per D_k (the
    # paper). "drift": one network pi(a | s, t_k) fitted on all D_k at once, t_k = k / K - 1/2 an
    # extra input and ln std linear in t_k, so that policy k is that network at t_k. PPO steps
    # that 2048 pairs cannot tell apart (HalfCheetah: KL 0.0025 per update, independent fits
    # differ by 0.3) still add up to a drift the pooled data does resolve (KL(pi_30 || pi_40) =
    # 0.18). The clone (pi_phi) is then the drift model at t_K: step 3's separate fit is skipped,
    # so clone_window, clone_pool_init and reward_init_steps do not apply.
    policy_model: str = "independent"
    holdout: float = 0.1  # fraction of each D_k held out to stop the policy fits early (0 = off)
    eval_every: int = 25  # steps between held-out checks
    patience: int = 10  # stop a fit after this many checks without a better held-out likelihood (0 = never)
    kl_target: str = "closed_form"  # closed_form | one_sample
    kl_steps: int = 100  # one_sample regression steps
    reward_init_steps: int = 3000
    # Trajectories pooled for pi_phi (the reward initialisation and the cloned policy): the last
    # clone_window ones, 0 = all K + 1. The paper fits D_K alone (1); on HalfCheetah 2048 noisy pairs
    # give a clone far below the learner (38 vs 386 true return at paper size), and pooling the 11
    # consecutive policies' data gives 244: they differ by small PPO steps.
    clone_window: int = 1
    # Start pi_phi from a fit on all K + 1 trajectories, then fine-tune it on the last clone_window
    # (held-out early stopping as everywhere): the pooled fit is a prior centred on the window's
    # average policy, and a learner that is still improving is ahead of that average.
    clone_pool_init: bool = False
    consistency_steps: int = 1000
    policy_hidden: int = 64  # like the PPO actor
    shaping_hidden: int = 128  # one tanh layer, for psi and rho
    # Hidden units of a state term c(s) added to r = ln pi_phi(a|s) (0 = the paper's pure
    # log-density). With a state-independent std, max_a ln pi_phi(a|s) is the same in every
    # state, so the paper's reward cannot say which states are better; Theorem 2's r_bar can
    # (its KL term depends on s). c starts at 0, so the initialisation is still ln pi_phi.
    state_head: int = 0
    # Episodic tasks (Hopper): termination leads to an absorbing state whose reward the paper fixes
    # at 0, while the recovered reward's level is arbitrary (a constant moves into the shaping),
    # so a negative level makes falling the best plan. With q in [0, 1], the absorbing state's
    # reward is the q-quantile of r over the observed pairs (DAC-style absorbing state; -1 = off).
    absorbing_quantile: float = -1.0
    clip_obs: float = 10.0
    seed: int = 0
    # Pairs per observed policy in one Adam step (0 = every pair). The paper: full batches of 2048.
    # Data beyond it is sampled (with replacement) each step, so a fit's time stops growing with the
    # pairs per policy (all 32 of the learner's envs: 65,536); at or above the data size, the full
    # batch is used exactly as with 0.
    batch_pairs: int = 2048

    def __post_init__(self):
        if self.batch_pairs < 0:
            raise ValueError(f"batch_pairs must be >= 0, got {self.batch_pairs}")
        # Checked here, not at fit time: an observer node learns of a bad value when it starts,
        # not after it has waited for K + 1 policies.
        if self.kl_target not in ("closed_form", "one_sample"):
            raise ValueError(f"kl_target must be closed_form or one_sample, got {self.kl_target!r}")
        if self.policy_model not in ("independent", "drift"):
            raise ValueError(f"policy_model must be independent or drift, got {self.policy_model!r}")
        if self.policy_model == "drift" and self.clone_pool_init:
            raise ValueError("clone_pool_init does not apply to policy_model=drift (its clone is the drift "
                             "model's last policy)")  # fmt: skip


class BatchedMLP(nn.Module):
    """n independent tanh MLPs evaluated with one batched matmul per layer. x: (n, B, in)."""

    def __init__(self, n: int, sizes: list[int], out_std: float = 1.0):
        super().__init__()
        self.W, self.b = nn.ParameterList(), nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            w = torch.empty(n, fan_out, fan_in)
            for j in range(n):
                nn.init.orthogonal_(w[j], out_std if i == len(sizes) - 2 else math.sqrt(2))
            self.W.append(nn.Parameter(w.transpose(1, 2).contiguous()))
            self.b.append(nn.Parameter(torch.zeros(n, 1, fan_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(zip(self.W, self.b, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.W) - 1:
                x = torch.tanh(x)
        return x


class BatchedGaussian(nn.Module):
    """n Gaussian policies (tanh MLP mean, state-independent log std), as the PPO actor."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.mean = BatchedMLP(n, [obs_dim, hidden, hidden, act_dim], out_std=0.01)
        self.log_std = nn.Parameter(torch.zeros(n, 1, act_dim))

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(act, self.mean(obs), self.log_std)

    def entropy(self) -> torch.Tensor:
        return (self.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1).squeeze(-1)  # (n,)

    def mean_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu = self.mean(obs)
        return mu, self.log_std.exp().expand_as(mu)

    @classmethod
    def from_actors(cls, states: list[dict[str, torch.Tensor]], names: list | None = None) -> BatchedGaussian:
        """The inverse of member_state: one member per ``ppo.GaussianActor`` state dict, all of one shape
        (``names`` label them in the error)."""
        names = names if names is not None else list(range(len(states)))
        shapes = [{k: tuple(v.shape) for k, v in sd.items()} for sd in states]
        want = {"log_std", *(f"mean.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias"))}
        for name, shape in zip(names, shapes, strict=True):
            if set(shape) != want or shape != shapes[0]:
                raise ValueError(f"policy {name} is not a GaussianActor state dict of the shape of policy "
                                 f"{names[0]}: {shape}")  # fmt: skip
        W0 = states[0]["mean.0.weight"]
        out = cls(len(states), W0.shape[1], states[0]["log_std"].shape[0], W0.shape[0])
        with torch.no_grad():
            for j, sd in enumerate(states):
                for i in range(len(out.mean.W)):
                    out.mean.W[i][j].copy_(sd[f"mean.{2 * i}.weight"].T)
                    out.mean.b[i][j, 0].copy_(sd[f"mean.{2 * i}.bias"])
                out.log_std[j, 0].copy_(sd["log_std"])
        return out

    def member_state(self, j: int) -> dict[str, torch.Tensor]:
        """Member j as a ``ppo.GaussianActor`` state dict (nn.Linear stores weights (out, in))."""
        out = {}
        for i, (w, b) in enumerate(zip(self.mean.W, self.mean.b, strict=True)):
            out[f"mean.{2 * i}.weight"] = w[j].detach().T.contiguous().clone()
            out[f"mean.{2 * i}.bias"] = b[j, 0].detach().clone()
        out["log_std"] = self.log_std[j, 0].detach().clone()
        return out


class DriftGaussian(BatchedGaussian):
    """One Gaussian policy conditioned on the time t of its update (the last input column):
    a tanh MLP mean of (s, t) and ln std = log_std + t * log_std_slope. The inherited entropy() is
    the one at t = 0, which is the mean over the centred t_k (entropy is linear in ln std)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__(1, obs_dim + 1, act_dim, hidden)
        self.log_std_slope = nn.Parameter(torch.zeros(1, 1, act_dim))

    def _log_std(self, x: torch.Tensor) -> torch.Tensor:
        return self.log_std + x[..., -1:] * self.log_std_slope

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(act, self.mean(obs), self._log_std(obs))

    def mean_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu = self.mean(obs)
        return mu, self._log_std(obs).exp().expand_as(mu)

    def member_state(self, j: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError("a drift model is no GaussianActor: export members(times).member_state(j)")

    def members(self, times: list[float]) -> BatchedGaussian:
        """The policies at ``times`` as independent members: t folds into the first layer's bias."""
        n, (W0, b0) = len(times), (self.mean.W[0][0], self.mean.b[0][0])  # (d + 1, h), (1, h)
        out = BatchedGaussian(n, W0.shape[0] - 1, self.log_std.shape[-1], W0.shape[1])
        t = torch.tensor(times, dtype=torch.float32).view(n, 1, 1)
        with torch.no_grad():
            out.mean.W[0].copy_(W0[:-1].expand(n, -1, -1))
            out.mean.b[0].copy_(b0 + t * W0[-1])
            for i in range(1, len(self.mean.W)):
                out.mean.W[i].copy_(self.mean.W[i].expand(n, -1, -1))
                out.mean.b[i].copy_(self.mean.b[i].expand(n, -1, -1))
            out.log_std.copy_(self.log_std + t * self.log_std_slope)
        return out


class RewardNet(nn.Module):
    """r(s, a) = ln pi_phi(a|s) [+ c(s)]: the reward model of steps 3-4, n members."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: int, state_head: int = 0,
                 density: BatchedGaussian | None = None):  # fmt: skip
        super().__init__()
        self.density = density if density is not None else BatchedGaussian(n, obs_dim, act_dim, hidden)
        self.state = BatchedMLP(n, [obs_dim, state_head, 1], out_std=0.0) if state_head else None

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        r = self.density.log_prob(obs, act)
        return r if self.state is None else r + self.state(obs)[..., 0]


@dataclass
class RewardModelResult:
    reward_state: dict[str, torch.Tensor]  # a RewardNet(1, ...) state dict
    architecture: dict
    cloned_policy: dict[str, torch.Tensor]  # ppo.GaussianActor state dict of the fitted pi_{K+1}
    obs_mean: np.ndarray  # normalisation of the reward model and the cloned policy (pi_{K+1}'s)
    obs_var: np.ndarray
    obs_count: float
    policy_indices: list[int]
    losses: dict[str, float]
    seconds: dict[str, float] = field(default_factory=dict)
    # Mean of rho_k over D_k's successor states (terminal ones included), per improvement: what the
    # fitted policies say consecutive policies differ by (a regression output with one_sample).
    kl_per_update: list[float] = field(default_factory=list)


def _stats(t: Trajectory) -> RunningMeanStd:
    n = RunningMeanStd(t.obs_dim)
    if t.obs_mean.size:
        n.mean, n.var, n.count = t.obs_mean.astype(np.float64), t.obs_var.astype(np.float64), t.obs_count
    else:  # the learner had no normalisation: identity
        n.mean, n.var = np.zeros(t.obs_dim), np.ones(t.obs_dim) - 1e-8
    return n


def _stack(arrays: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad (B_k, d) arrays to (n, B_max, d) and return the (n, B_max) validity mask."""
    B = max(a.shape[0] for a in arrays)
    out = np.zeros((len(arrays), B, arrays[0].shape[1]), np.float32)
    mask = np.zeros((len(arrays), B), np.float32)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = a
        mask[i, : a.shape[0]] = 1.0
    return torch.as_tensor(out), torch.as_tensor(mask)


class FitCancelled(Exception):
    """Raised inside a fit when its ``should_stop`` says so (a node shutting down)."""


StopCheck = Callable[[], bool] | None


def _check(should_stop: StopCheck, step: int) -> None:
    if should_stop is not None and step % 25 == 0 and should_stop():
        raise FitCancelled("Algorithm 1 cancelled")


def _fit(params, loss_fn, steps: int, lr: float, should_stop: StopCheck = None) -> float:
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.zeros(())
    for step in range(steps):
        _check(should_stop, step)
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


class _Sampler:
    """Row indices of one step: all rows when ``batch`` is 0 or covers them, else ``batch`` drawn
    uniformly with replacement (randint, not a permutation of up to 1.4M rows per step)."""

    def __init__(self, rows: int, batch: int, seed: int):
        self.rows, self.batch = rows, batch
        self.full = batch <= 0 or batch >= rows
        self.gen = torch.Generator().manual_seed(seed + 1)

    def __call__(self) -> torch.Tensor:
        return torch.randint(self.rows, (self.batch,), generator=self.gen)


def fit_policies(obs: torch.Tensor, act: torch.Tensor, mask: torch.Tensor, cfg: Algorithm1Config,
                 should_stop: StopCheck = None, init: BatchedGaussian | None = None,
                 held: torch.Tensor | None = None, model: BatchedGaussian | None = None, batch: int = 0
                 ) -> BatchedGaussian:  # fmt: skip
    """Step 1 (and 3): ML + entropy fit of one Gaussian per member. obs (n, B, d), act (n, B, a).
    ``model``: the (untrained) network to fit instead of a new BatchedGaussian. ``batch``: rows per
    member in one step (0 or >= B: all of them), drawn with replacement; the held-out checks see all.

    A 64-64 network memorises 2048 noisy pairs within a few thousand full-batch steps (the fitted
    std then collapses far below the learner's), so ``holdout`` of each batch is kept aside and
    every member keeps the parameters of its best held-out likelihood.
    """
    n, B, d = obs.shape
    pol = model if model is not None else BatchedGaussian(n, d, act.shape[-1], cfg.policy_hidden)
    if init is not None:  # every member starts from init's member 0
        with torch.no_grad():
            for p, q in zip(pol.parameters(), init.parameters(), strict=True):
                p.copy_(q[:1].expand_as(p))
    steps = cfg.policy_steps
    g = torch.Generator().manual_seed(cfg.seed)
    if held is None:
        held = (torch.rand(n, B, generator=g) < cfg.holdout).float()
    held = held * mask
    train_m = mask - held
    denom, held_denom = train_m.sum(1).clamp(min=1), held.sum(1)
    best = [p.detach().clone() for p in pol.parameters()]
    best_nll = torch.full((n,), float("inf"))
    stale = 0
    opt = torch.optim.Adam(pol.parameters(), lr=cfg.learning_rate)
    sample = _Sampler(B, batch, cfg.seed)
    for step in range(steps + 1):
        _check(should_stop, step)
        check = cfg.holdout > 0 and (step % cfg.eval_every == 0 or step == steps)
        lp = pol.log_prob(obs, act) if sample.full else None
        if check:
            with torch.no_grad():
                lp_all = lp if lp is not None else pol.log_prob(obs, act)
                assert lp_all.shape == mask.shape
                nll = -(lp_all * held).sum(1) / held_denom.clamp(min=1)
                better = (nll < best_nll) & (held_denom > 0)
                best_nll = torch.where(better, nll, best_nll)
                for keep, p in zip(best, pol.parameters(), strict=True):
                    keep[better] = p.detach()[better]
                stale = 0 if better.any() else stale + 1
                if cfg.patience and stale >= cfg.patience:
                    break
        if step == steps:
            break
        if sample.full:
            loss = -((lp * train_m).sum(1) / denom + cfg.entropy_coef * pol.entropy()).sum()
        else:
            idx = sample()
            m = train_m[:, idx]
            lp = pol.log_prob(obs[:, idx], act[:, idx])
            loss = -((lp * m).sum(1) / m.sum(1).clamp(min=1) + cfg.entropy_coef * pol.entropy()).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if cfg.holdout > 0:
        with torch.no_grad():
            for keep, p in zip(best, pol.parameters(), strict=True):
                p.copy_(torch.where(torch.isfinite(best_nll).view(-1, *[1] * (p.dim() - 1)), keep, p))
    return pol


def fit_reward(trajectories: list[Trajectory], cfg: Algorithm1Config, should_stop: StopCheck = None,
               policies: dict[int, dict[str, torch.Tensor]] | None = None) -> RewardModelResult:  # fmt: skip
    """Algorithm 1 on K + 1 >= 2 consecutive-policy trajectories (continuous actions).
    ``should_stop`` is polled every 25 steps of the policy, reward-initialisation and consistency
    fits (not the short one-sample KL regression); True raises FitCancelled.
    ``policies``: the learner's real policies (``ppo.GaussianActor`` state dicts by policy index, one
    per trajectory) in place of step 1's fits, and the last of them as pi_phi: a reference that says
    what estimating both from one trajectory per policy costs. No observer has them. They must have
    run on observations clipped at ``cfg.clip_obs``, as the trajectories' statistics are applied here."""
    if len(trajectories) < 2:
        raise ValueError(f"need trajectories of at least 2 policies, got {len(trajectories)}")
    trajectories = sorted(trajectories, key=lambda t: t.policy_index)
    d, a_dim = trajectories[0].obs_dim, trajectories[0].act_dim
    if any((t.obs_dim, t.act_dim) != (d, a_dim) for t in trajectories):
        raise ValueError("all trajectories need the same obs_dim and act_dim")
    if any(t.num_states or t.num_actions for t in trajectories):
        raise ValueError("discrete trajectories: use algorithm1_tabular")
    torch.manual_seed(cfg.seed)
    K = len(trajectories) - 1
    seconds = {}
    norms = [_stats(t) for t in trajectories]
    last = norms[-1]
    clip = cfg.clip_obs

    # 1. per-k policies, each on its own normalisation.
    t0 = time.perf_counter()
    own_obs, mask = _stack([nm.normalize(t.observations, clip) for nm, t in zip(norms, trajectories, strict=True)])
    acts, _ = _stack([t.actions for t in trajectories])
    drift, hidden = None, cfg.policy_hidden
    if policies is not None:
        missing = [t.policy_index for t in trajectories if t.policy_index not in policies]
        if missing:
            raise ValueError(f"policies has no policy for trajectories {missing}")
        index = [t.policy_index for t in trajectories]
        pols = BatchedGaussian.from_actors([policies[k] for k in index], names=index)
        if (pols.mean.W[0].shape[1], pols.log_std.shape[-1]) != (d, a_dim):
            raise ValueError(f"policies are for obs_dim {pols.mean.W[0].shape[1]}, act_dim {pols.log_std.shape[-1]}; "
                             f"the trajectories have {d}, {a_dim}")  # fmt: skip
        hidden = pols.mean.W[0].shape[2]
    elif cfg.policy_model == "drift":
        times = [k / K - 0.5 for k in range(K + 1)]
        t_col = torch.tensor(times).view(-1, 1, 1).expand(-1, own_obs.shape[1], 1)
        x = torch.cat([own_obs, t_col], -1).reshape(1, -1, d + 1)
        drift = DriftGaussian(d, a_dim, cfg.policy_hidden)
        fit_policies(x, acts.reshape(1, -1, a_dim), mask.reshape(1, -1), cfg, should_stop, model=drift,
                     batch=cfg.batch_pairs * (K + 1))  # fmt: skip
        pols = drift.members(times)
    elif cfg.policy_model == "independent":
        pols = fit_policies(own_obs, acts, mask, cfg, should_stop, batch=cfg.batch_pairs)
    else:
        raise ValueError(f"policy_model must be independent or drift, got {cfg.policy_model!r}")
    seconds["policies"] = time.perf_counter() - t0

    # Targets for improvement k live on D_k: s, a, s' of trajectory k.
    mk = mask[:K]
    term = _stack([t.terminated[:, None].astype(np.float32) for t in trajectories[:K]])[0][..., 0]  # (K, B)
    live = 1.0 - term
    with torch.no_grad():
        # ln pi_{k+1}(a|s) on D_k, with pi_{k+1}'s normalisation.
        obs_next_norm, _ = _stack([norms[k + 1].normalize(trajectories[k].observations, clip) for k in range(K)])
        lp_next = _member_slice_log_prob(pols, obs_next_norm, acts[:K], offset=1)  # (K, B)
    t0 = time.perf_counter()
    if cfg.kl_target == "closed_form":
        with torch.no_grad():
            s2_k, _ = _stack([norms[k].normalize(trajectories[k].next_observations, clip) for k in range(K)])
            s2_k1, _ = _stack([norms[k + 1].normalize(trajectories[k].next_observations, clip) for k in range(K)])
            mu_p, sd_p = _member_slice_mean_std(pols, s2_k, offset=0)
            mu_q, sd_q = _member_slice_mean_std(pols, s2_k1, offset=1)
            rho_next = gaussian_kl(mu_p, sd_p, mu_q, sd_q)  # (K, B)
    elif cfg.kl_target == "one_sample":
        rho_next = _one_sample_rho(pols, trajectories, norms, acts, mk, cfg)
    else:
        raise ValueError(f"kl_target must be closed_form or one_sample, got {cfg.kl_target!r}")
    seconds["divergences"] = time.perf_counter() - t0
    target = cfg.alpha_m * (lp_next + cfg.gamma * live * rho_next)
    assert target.shape == (K, mask.shape[1]), target.shape

    # 3. reward initialisation: ln pi_phi fitted on D_K, or on the last clone_window trajectories
    # (each on its own policy's normalisation, as in step 1); the last normalisation from here on.
    t0 = time.perf_counter()
    s_last, _ = _stack([last.normalize(t.observations, clip) for t in trajectories[:K]])
    # f_k(s') needs no pass of its own where s' is the next row's s (all but the episode ends).
    s_both, s2_index = _states_and_successors(
        [last.normalize(t.observations, clip) for t in trajectories[:K]],
        [last.normalize(t.next_observations, clip) for t in trajectories[:K]],
    )
    w = K + 1 if cfg.clone_window <= 0 else min(cfg.clone_window, K + 1)
    obs_K, act_K, mask_K = (x[-w:].reshape(1, -1, x.shape[-1]) for x in (own_obs, acts, mask[..., None]))
    init_cfg = Algorithm1Config(**{**cfg.__dict__, "policy_steps": cfg.reward_init_steps})
    prior, held_K = None, None
    if drift is not None or policies is not None:  # pi_phi is step 1's policy K
        density = BatchedGaussian(1, d, a_dim, hidden)
        density.load_state_dict({k: v[K:] for k, v in pols.state_dict().items()})
    else:
        if cfg.clone_pool_init and w < K + 1:
            # One held-out draw for both fits: the fine-tune must not be stopped on pairs the prior fitted.
            held = (torch.rand(mask.shape, generator=torch.Generator().manual_seed(cfg.seed)) < cfg.holdout).float()
            obs_p, act_p = (x.reshape(1, -1, x.shape[-1]) for x in (own_obs, acts))
            prior = fit_policies(obs_p, act_p, mask.reshape(1, -1), init_cfg, should_stop, held=held.reshape(1, -1),
                                 batch=cfg.batch_pairs * (K + 1))  # fmt: skip
            held_K = held[-w:].reshape(1, -1)
        density = fit_policies(obs_K, act_K, mask_K[..., 0], init_cfg, should_stop, init=prior, held=held_K,
                               batch=cfg.batch_pairs * w)  # fmt: skip
    reward = RewardNet(1, d, a_dim, hidden, cfg.state_head, density)
    cloned = density.member_state(0)  # pi_phi: the behaviour-cloned last policy, before step 4
    seconds["reward_init"] = time.perf_counter() - t0

    # 4. consistency with one shaping network per improvement.
    t0 = time.perf_counter()
    shaping = BatchedMLP(K, [d, cfg.shaping_hidden, 1])
    acts_K = acts[:K]
    denom = mk.sum(1)
    B = s_last.shape[1]

    sample = _Sampler(B, cfg.batch_pairs, cfg.seed + 2)
    s2_states = None if sample.full else s_both.gather(1, s2_index[..., None].expand(-1, -1, d))  # (K, B, d)

    def consistency():
        if sample.full:
            r = reward(s_last.reshape(1, -1, d), acts_K.reshape(1, -1, a_dim)).reshape(K, -1)
            f = shaping(s_both)[..., 0]
            f_s, f_s2 = f[:, :B], f.gather(1, s2_index)
            resid = target - r - f_s + cfg.gamma * live * f_s2
            assert resid.shape == mk.shape, resid.shape
            return ((resid**2 * mk).sum(1) / denom).sum()
        i = sample()
        s, m = s_last[:, i], mk[:, i]
        r = reward(s.reshape(1, -1, d), acts_K[:, i].reshape(1, -1, a_dim)).reshape(K, -1)
        resid = target[:, i] - r - shaping(s)[..., 0] + cfg.gamma * live[:, i] * shaping(s2_states[:, i])[..., 0]
        return ((resid**2 * m).sum(1) / m.sum(1).clamp(min=1)).sum()

    final = _fit(list(reward.parameters()) + list(shaping.parameters()), consistency, cfg.consistency_steps,
                 cfg.learning_rate, should_stop)  # fmt: skip
    seconds["consistency"] = time.perf_counter() - t0
    absorbing = 0.0
    if cfg.absorbing_quantile >= 0:
        with torch.no_grad():
            r = reward(s_last.reshape(1, -1, d), acts_K.reshape(1, -1, a_dim)).reshape(K, -1)
        absorbing = float(torch.quantile(r[mk > 0], min(cfg.absorbing_quantile, 1.0)))
    arch = {"kind": "gaussian_log_density", "obs_dim": d, "act_dim": a_dim, "hidden": hidden,
            "alpha_m": cfg.alpha_m, "gamma": cfg.gamma, "clip_obs": clip, "improvements": K, "kl_target": cfg.kl_target,
            "policy_model": "given" if policies is not None else cfg.policy_model, "state_head": cfg.state_head,
            "absorbing_reward": absorbing}  # fmt: skip
    return RewardModelResult(
        reward_state={k: v.detach().clone() for k, v in reward.state_dict().items()},
        architecture=arch,
        cloned_policy=cloned,
        obs_mean=last.mean.copy(),
        obs_var=last.var.copy(),
        obs_count=float(last.count),
        policy_indices=[int(t.policy_index) for t in trajectories],
        losses={"consistency": final / K},
        seconds=seconds,
        kl_per_update=((rho_next * mk).sum(1) / denom).tolist(),
    )


def _states_and_successors(obs: list[np.ndarray], next_obs: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, B + E, d) states: each trajectory's s, padded to B, then the E successors s' that are
    not the next row's s; and the (K, B) index of every s' in it."""
    B = max(o.shape[0] for o in obs)
    extra = []
    index = np.zeros((len(obs), B), np.int64)
    for k, (o, o2) in enumerate(zip(obs, next_obs, strict=True)):
        n = o.shape[0]
        reuse = np.zeros(n, bool)
        reuse[:-1] = (o2[:-1] == o[1:]).all(axis=1)
        index[k, :n] = np.where(reuse, np.arange(1, n + 1), 0)
        extra.append(o2[~reuse])
        index[k, np.flatnonzero(~reuse)] = B + np.arange(int((~reuse).sum()))
    E = max(e.shape[0] for e in extra)
    out = np.zeros((len(obs), B + E, obs[0].shape[1]), np.float32)
    for k, (o, e) in enumerate(zip(obs, extra, strict=True)):
        out[k, : o.shape[0]], out[k, B : B + e.shape[0]] = o, e
    return torch.as_tensor(out), torch.as_tensor(index)


def _member_slice_mean_std(pols: BatchedGaussian, obs: torch.Tensor, offset: int):
    """Mean and std of members offset .. offset + n - 1 on blocks 0 .. n - 1 of obs (n, B, d):
    block k is evaluated by pi_{k + offset}."""
    n = obs.shape[0]
    x = obs
    for i, (w, b) in enumerate(zip(pols.mean.W, pols.mean.b, strict=True)):
        x = torch.baddbmm(b[offset : offset + n], x, w[offset : offset + n])
        if i < len(pols.mean.W) - 1:
            x = torch.tanh(x)
    return x, pols.log_std[offset : offset + n].exp().expand_as(x)


def _member_slice_log_prob(pols: BatchedGaussian, obs, act, offset: int) -> torch.Tensor:
    mu, std = _member_slice_mean_std(pols, obs, offset)
    return gaussian_log_prob(act, mu, std.log())


def _one_sample_rho(pols, trajectories, norms, acts, mk, cfg) -> torch.Tensor:
    """Regress rho_k(s) on ln pi_k(a|s) - ln pi_{k+1}(a|s) over D_k; return rho_k at s'."""
    K = len(trajectories) - 1
    clip = cfg.clip_obs
    with torch.no_grad():
        own, _ = _stack([norms[k].normalize(trajectories[k].observations, clip) for k in range(K)])
        nxt, _ = _stack([norms[k + 1].normalize(trajectories[k].observations, clip) for k in range(K)])
        y = _member_slice_log_prob(pols, own, acts[:K], 0) - _member_slice_log_prob(pols, nxt, acts[:K], 1)
    last = norms[-1]
    s, _ = _stack([last.normalize(t.observations, clip) for t in trajectories[:K]])
    s2, _ = _stack([last.normalize(t.next_observations, clip) for t in trajectories[:K]])
    rho = BatchedMLP(K, [s.shape[-1], cfg.shaping_hidden, 1])
    denom = mk.sum(1)
    _fit(rho.parameters(), lambda: ((((rho(s)[..., 0] - y) ** 2) * mk).sum(1) / denom).sum(), cfg.kl_steps,
         cfg.learning_rate)  # fmt: skip
    with torch.no_grad():
        return rho(s2)[..., 0]


class RewardFunction:
    """r(s, a) of a fitted model for the observer's PPO: raw observations in, (N,) rewards out."""

    def __init__(self, reward_state: dict[str, torch.Tensor], architecture: dict, obs_mean, obs_var, obs_count=1.0):
        a = architecture
        if a.get("kind") != "gaussian_log_density":
            raise ValueError(f"unsupported reward architecture {a.get('kind')!r}")
        self.net = RewardNet(1, a["obs_dim"], a["act_dim"], a["hidden"], int(a.get("state_head", 0)))
        self.net.load_state_dict(reward_state)
        self.norm = RunningMeanStd(a["obs_dim"])
        self.norm.mean, self.norm.var, self.norm.count = np.asarray(obs_mean), np.asarray(obs_var), obs_count
        self.clip = a["clip_obs"]
        # Living a step earns r - r_abs, and termination 0, which is the same objective as an absorbing
        # state paying r_abs forever: sum_{t<T} g^t r_t + g^T r_abs / (1 - g) = sum_{t<T} g^t (r_t - r_abs) + const.
        self.absorbing = float(a.get("absorbing_reward", 0.0))

    def __call__(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray | None = None) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(self.norm.normalize(obs, self.clip))[None]
            r = self.net(x, torch.as_tensor(act, dtype=torch.float32)[None])[0].numpy()
        return r - self.absorbing if self.absorbing else r
