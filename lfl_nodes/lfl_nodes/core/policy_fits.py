"""Steps 1 and 3 of Algorithm 1: Gaussian policies fitted to observed pairs by maximum likelihood
+ lambda * entropy. n members train at once as one batched network (each with its own weights);
the drift model is one network pi(a | s, t) whose members are its values at the policies' times."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from lfl_nodes.core.allocator import retain_freed_memory
from lfl_nodes.core.gaussian import gaussian_entropy, gaussian_log_prob
from lfl_nodes.core.metrics import eta_s

if TYPE_CHECKING:
    from lfl_nodes.core.algorithm1 import Algorithm1Config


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
    """n Gaussian policies (tanh MLP mean, state-independent log std), as the PPO actor.
    ``state_std``: ln std(s) = log_std + a second head of the mean network (0 at the start), a
    policy that can be surer in some states than in others (step 1's improvements only: no PPO
    actor has it, so it is never exported as one)."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: int, state_std: bool = False):
        super().__init__()
        self.state_std = state_std
        self.mean = BatchedMLP(n, [obs_dim, hidden, hidden, act_dim * (2 if state_std else 1)], out_std=0.01)
        self.log_std = nn.Parameter(torch.zeros(n, 1, act_dim))

    def mean_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, ln std) on obs."""
        out = self.mean(obs)
        if not self.state_std:
            return out, self._log_std(obs)
        a = self.log_std.shape[-1]
        return out[..., :a], self._log_std(obs) + out[..., a:]

    def _log_std(self, obs: torch.Tensor) -> torch.Tensor:
        return self.log_std

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.log_prob_and_log_std(obs, act)[0]

    def log_prob_and_log_std(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ln pi(act | obs) and the ln std it used (for entropy(), from the same forward pass)."""
        mu, log_std = self.mean_log_std(obs)
        return gaussian_log_prob(act, mu, log_std), log_std

    def entropy(self, log_std: torch.Tensor | None = None, weight: torch.Tensor | None = None) -> torch.Tensor:
        """(n,): each member's entropy; with ``state_std``, its ``weight``-ed mean over the rows whose
        ln std (n, B, a) log_prob_and_log_std gave."""
        if not self.state_std:
            return (self.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1).squeeze(-1)
        h = gaussian_entropy(log_std)  # (n, B)
        return (h * weight).sum(1) / weight.sum(1).clamp(min=1)

    def mean_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.mean_log_std(obs)
        return mu, log_std.exp().expand_as(mu)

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
        if self.state_std:
            raise ValueError("a state-dependent std is no GaussianActor's")
        out = {}
        for i, (w, b) in enumerate(zip(self.mean.W, self.mean.b, strict=True)):
            out[f"mean.{2 * i}.weight"] = w[j].detach().T.contiguous().clone()
            out[f"mean.{2 * i}.bias"] = b[j, 0].detach().clone()
        out["log_std"] = self.log_std[j, 0].detach().clone()
        return out


class DriftGaussian(BatchedGaussian):
    """One Gaussian policy conditioned on the time t of its update (the last input column):
    a tanh MLP mean of (s, t) and ln std = log_std + t * log_std_slope (+ the state head with
    ``state_std``). The fixed-std entropy() is the one at t = 0, which is the mean over the centred
    t_k (entropy is linear in ln std)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, state_std: bool = False):
        super().__init__(1, obs_dim + 1, act_dim, hidden, state_std)
        self.log_std_slope = nn.Parameter(torch.zeros(1, 1, act_dim))

    def _log_std(self, x: torch.Tensor) -> torch.Tensor:
        return self.log_std + x[..., -1:] * self.log_std_slope

    def member_state(self, j: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError("a drift model is no GaussianActor: export members(times).member_state(j)")

    def members(self, times: list[float]) -> BatchedGaussian:
        """The policies at ``times`` as independent members: t folds into the first layer's bias."""
        n, (W0, b0) = len(times), (self.mean.W[0][0], self.mean.b[0][0])  # (d + 1, h), (1, h)
        out = BatchedGaussian(n, W0.shape[0] - 1, self.log_std.shape[-1], W0.shape[1], self.state_std).to(W0.device)
        t = torch.tensor(times, dtype=torch.float32, device=W0.device).view(n, 1, 1)
        with torch.no_grad():
            out.mean.W[0].copy_(W0[:-1].expand(n, -1, -1))
            out.mean.b[0].copy_(b0 + t * W0[-1])
            for i in range(1, len(self.mean.W)):
                out.mean.W[i].copy_(self.mean.W[i].expand(n, -1, -1))
                out.mean.b[i].copy_(self.mean.b[i].expand(n, -1, -1))
            out.log_std.copy_(self.log_std + t * self.log_std_slope)
        return out


class FitCancelled(Exception):
    """Raised inside a fit when its ``should_stop`` says so (a node shutting down)."""


StopCheck = Callable[[], bool] | None


@dataclass(frozen=True)
class FitStep:
    """Where a running fit is: ``step`` of ``steps``, the seconds left at its pace so far
    (``bound``: at most that, as held-out early stopping can end the fit sooner) and the training
    loss of its last step (NaN before the first)."""

    step: int
    steps: int
    eta_s: float
    bound: bool = False
    loss: float = math.nan

    def __str__(self) -> str:
        eta = f", ETA {'<= ' if self.bound else ''}{self.eta_s:.0f} s" if math.isfinite(self.eta_s) else ""
        loss = f", loss {self.loss:.4g}" if math.isfinite(self.loss) else ""
        return f"step {self.step}/{self.steps}{loss}{eta}"


class StepTracker:
    """What a fit's stop check is told every 25 steps (``check_stop``'s ``at_step``): the running
    fit's step, its total and when it started, so that a progress report can say how far it is."""

    def __init__(self):
        self.at: tuple[int, int, bool, float] | None = None
        self.t0 = time.perf_counter()

    def __call__(self, step: int, steps: int, bound: bool = False, loss: float = math.nan) -> None:
        if step == 0:  # a new fit (a phase can run two: the clone's prior, then its fine-tune)
            self.t0 = time.perf_counter()
        self.at = (step, steps, bound, loss)

    def now(self) -> FitStep | None:
        if self.at is None:
            return None
        step, steps, bound, loss = self.at
        return FitStep(step, steps, eta_s(step, steps, time.perf_counter() - self.t0), bound, loss)


# progress(phase, seconds, done, at): a phase ended (done, its seconds) or is running (seconds so
# far, ``at`` where its running fit is, None where it has no steps to count).
Progress = Callable[[str, float, bool, FitStep | None], None] | None


def check_stop(should_stop: StopCheck, step: int, steps: int = 0, bound: bool = False,
               loss: torch.Tensor | None = None) -> None:  # fmt: skip
    """Every 25 steps: tell ``should_stop``'s ``at_step`` (if it has one, e.g. a StepTracker) where
    the fit is and its last step's ``loss``, then poll it; True raises FitCancelled."""
    if should_stop is None or step % 25:
        return
    at_step = getattr(should_stop, "at_step", None)
    if at_step is not None:
        at_step(step, steps, bound, float(loss.detach()) if loss is not None and step > 0 else math.nan)
    if should_stop():
        raise FitCancelled("Algorithm 1 cancelled")


def fit_loop(params, loss_fn, steps: int, lr: float, should_stop: StopCheck = None) -> float:
    """``steps`` Adam steps on ``loss_fn()`` (which draws its own batch, if any); returns the last loss."""
    retain_freed_memory()
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.zeros(())
    for step in range(steps):
        check_stop(should_stop, step, steps, loss=loss)
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


class Sampler:
    """Row indices of one sampled step: ``batch`` drawn uniformly with replacement (randint, not a
    permutation of up to 1.4M rows per step), on the CPU, so that every device sees the same
    batches. ``full`` (``batch`` 0 or covering every row): the callers take all rows, undrawn."""

    def __init__(self, rows: int, batch: int, seed: int, device: torch.device | None = None):
        self.rows, self.batch, self.device = rows, batch, device
        self.full = batch <= 0 or batch >= rows
        self.gen = torch.Generator().manual_seed(seed + 1)

    def __call__(self) -> torch.Tensor:
        return torch.randint(self.rows, (self.batch,), generator=self.gen).to(self.device)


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
    dev = obs.device
    pol = model if model is not None else BatchedGaussian(n, d, act.shape[-1], cfg.policy_hidden).to(dev)
    if init is not None:  # every member starts from init's member 0
        with torch.no_grad():
            for p, q in zip(pol.parameters(), init.parameters(), strict=True):
                p.copy_(q[:1].expand_as(p))
    steps = cfg.policy_steps
    g = torch.Generator().manual_seed(cfg.seed)
    if held is None:
        held = (torch.rand(n, B, generator=g) < cfg.holdout).float().to(dev)
    held = held * mask
    train_m = mask - held
    denom = train_m.sum(1).clamp(min=1)
    best = _BestHeldOut(pol, held, cfg.patience)
    retain_freed_memory()
    opt = torch.optim.Adam(pol.parameters(), lr=cfg.learning_rate)
    sample = Sampler(B, batch, cfg.seed, dev)
    loss = None
    for step in range(steps + 1):
        check_stop(should_stop, step, steps, bound=cfg.holdout > 0 and cfg.patience > 0, loss=loss)
        check = cfg.holdout > 0 and (step % cfg.eval_every == 0 or step == steps)
        lp, ls = pol.log_prob_and_log_std(obs, act) if sample.full else (None, None)
        if check:
            with torch.no_grad():
                lp_all = lp if lp is not None else pol.log_prob(obs, act)
                assert lp_all.shape == mask.shape
                if best.update(lp_all):
                    break
        if step == steps:
            break
        if sample.full:
            loss = -((lp * train_m).sum(1) / denom + cfg.entropy_coef * pol.entropy(ls, train_m)).sum()
        else:
            idx = sample()
            m = train_m[:, idx]
            lp, ls = pol.log_prob_and_log_std(obs[:, idx], act[:, idx])
            ent = pol.entropy(ls, m)
            loss = -((lp * m).sum(1) / m.sum(1).clamp(min=1) + cfg.entropy_coef * ent).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if cfg.holdout > 0:
        best.restore()
    finite = best.nll[torch.isfinite(best.nll)]
    # What the fit reached, for metrics: the best held-out negative log-likelihood per pair (mean
    # over members) and the steps taken before early stopping.
    pol.fit_info = {"steps": float(step), **({"holdout_nll": float(finite.mean())} if finite.numel() else {})}
    return pol


class _BestHeldOut:
    """Early stopping per member: each member's parameters at its best held-out likelihood so far,
    and how many checks in a row improved no member."""

    def __init__(self, pol: nn.Module, held: torch.Tensor, patience: int):
        self.pol, self.held, self.patience = pol, held, patience
        self.held_denom = held.sum(1)
        self.params = [p.detach().clone() for p in pol.parameters()]
        self.nll = torch.full((held.shape[0],), float("inf"), device=held.device)
        self.stale = 0

    def update(self, lp_all: torch.Tensor) -> bool:
        """Keep the members whose held-out NLL improved on ``lp_all`` (n, B); True: stop now."""
        nll = -(lp_all * self.held).sum(1) / self.held_denom.clamp(min=1)
        better = (nll < self.nll) & (self.held_denom > 0)
        self.nll = torch.where(better, nll, self.nll)
        for keep, p in zip(self.params, self.pol.parameters(), strict=True):
            keep[better] = p.detach()[better]
        self.stale = 0 if better.any() else self.stale + 1
        return bool(self.patience) and self.stale >= self.patience

    def restore(self) -> None:
        """Every member with a finite best NLL back to its best parameters."""
        with torch.no_grad():
            for keep, p in zip(self.params, self.pol.parameters(), strict=True):
                p.copy_(torch.where(torch.isfinite(self.nll).view(-1, *[1] * (p.dim() - 1)), keep, p))


def member_slice_mean_std(pols: BatchedGaussian, obs: torch.Tensor, offset: int):
    """Mean and std of members offset .. offset + n - 1 on blocks 0 .. n - 1 of obs (n, B, d):
    block k is evaluated by pi_{k + offset}."""
    n = obs.shape[0]
    x = obs
    for i, (w, b) in enumerate(zip(pols.mean.W, pols.mean.b, strict=True)):
        x = torch.baddbmm(b[offset : offset + n], x, w[offset : offset + n])
        if i < len(pols.mean.W) - 1:
            x = torch.tanh(x)
    log_std = pols.log_std[offset : offset + n]
    if pols.state_std:
        a = log_std.shape[-1]
        x, log_std = x[..., :a], log_std + x[..., a:]
    return x, log_std.exp().expand_as(x)


def member_slice_log_prob(pols: BatchedGaussian, obs, act, offset: int) -> torch.Tensor:
    mu, std = member_slice_mean_std(pols, obs, offset)
    return gaussian_log_prob(act, mu, std.log())
