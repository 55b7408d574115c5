"""Step 2 of Algorithm 1: what each observed improvement pi_k -> pi_{k+1} says about the reward.
Inverting a soft policy improvement (Theorem 1), the reward up to shaping is
alpha_m (ln pi_{k+1}(a|s) + gamma KL(pi_k(.|s') || pi_{k+1}(.|s'))), with the KL rho_k in closed
form between the fitted Gaussians or regressed on one-sample log-ratios as in the paper.

A trust-region step, pi_{k+1}(.|s) = argmax_pi E_pi[Q_k(s, .)] + alpha H(pi) - beta KL(pi || pi_k),
has pi_{k+1} = exp((Q_k + beta ln pi_k) / (alpha + beta)) / Z_k. Its soft value at s' is
(alpha + beta)(ln Z_k(s') - KL(pi_k || pi_{k+1})(s')), and r = Q_k - gamma E V_k(s') gives
r(s, a) = (alpha + beta)[ln pi_{k+1}(a|s) + gamma rho_k(s')] - beta ln pi_k(a|s) + f(s) - gamma f(s')
with f = (alpha + beta) ln Z_k: the same shaping form, so step 4 is unchanged (beta = 0: Theorem 1)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from lfl_nodes.core.gaussian import gaussian_kl
from lfl_nodes.core.policy_fits import (
    BatchedGaussian,
    BatchedMLP,
    fit_loop,
    member_slice_log_prob,
    member_slice_mean_std,
)

if TYPE_CHECKING:
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.observed import Observed


def improvement_targets(
    obs: Observed, pols: BatchedGaussian, cfg: Algorithm1Config
) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha_m (ln pi_{k+1}(a|s) + gamma rho_k(s')) on D_k (with beta_m: (alpha_m + beta_m) times
    that, minus beta_m ln pi_k(a|s)), and rho_k(s'): both (K, B)."""
    K, norms = obs.K, obs.norms
    with torch.no_grad():
        # ln pi_{k+1}(a|s) on D_k, with pi_{k+1}'s normalisation.
        s_next_norm = obs.normalized("observations", lambda k: norms[k + 1], last=K)
        lp_next = member_slice_log_prob(pols, s_next_norm, obs.acts[:K], offset=1)
        if cfg.kl_target == "closed_form":
            s2_own = obs.normalized("next_observations", lambda k: norms[k], last=K)
            s2_next = obs.normalized("next_observations", lambda k: norms[k + 1], last=K)
            mu_p, sd_p = member_slice_mean_std(pols, s2_own, offset=0)
            mu_q, sd_q = member_slice_mean_std(pols, s2_next, offset=1)
            rho_next = gaussian_kl(mu_p, sd_p, mu_q, sd_q)
    if cfg.kl_target == "one_sample":
        rho_next = one_sample_rho(obs, pols, cfg)
    target = (cfg.alpha_m + cfg.beta_m) * (lp_next + cfg.gamma * obs.live * rho_next)
    if cfg.beta_m > 0:  # a trust-region learner's step: minus beta_m ln pi_k(a|s), pi_k on its own normalisation
        with torch.no_grad():
            target = target - cfg.beta_m * member_slice_log_prob(pols, obs.own_obs[:K], obs.acts[:K], offset=0)
    assert target.shape == (K, obs.mask.shape[1]), target.shape
    return target, rho_next


def one_sample_rho(obs: Observed, pols: BatchedGaussian, cfg: Algorithm1Config) -> torch.Tensor:
    """Regress rho_k(s) on ln pi_k(a|s) - ln pi_{k+1}(a|s) over D_k; return rho_k at s'."""
    K, norms, acts, mk = obs.K, obs.norms, obs.acts, obs.mask[: obs.K]
    with torch.no_grad():
        own = obs.own_obs[:K]
        nxt = obs.normalized("observations", lambda k: norms[k + 1], last=K)
        y = member_slice_log_prob(pols, own, acts[:K], 0) - member_slice_log_prob(pols, nxt, acts[:K], 1)
    s = obs.normalized("observations", lambda k: norms[-1], last=K)
    s2 = obs.normalized("next_observations", lambda k: norms[-1], last=K)
    rho = BatchedMLP(K, [s.shape[-1], cfg.shaping_hidden, 1]).to(obs.device)
    denom = mk.sum(1)
    fit_loop(rho.parameters(), lambda: ((((rho(s)[..., 0] - y) ** 2) * mk).sum(1) / denom).sum(), cfg.kl_steps,
             cfg.learning_rate)  # fmt: skip
    with torch.no_grad():
        return rho(s2)[..., 0]
