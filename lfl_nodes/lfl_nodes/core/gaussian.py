"""Diagonal Gaussian densities, written out: torch.distributions.Normal validates its arguments and
builds objects on every call, about 2x slower here, and these run thousands of times per fit and
per PPO update."""

from __future__ import annotations

import math

import torch

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_log_prob(act: torch.Tensor, mu: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """ln N(act; mu, exp(log_std)^2) summed over the last axis; log_std broadcasts against mu."""
    z = (act - mu) * torch.exp(-log_std)
    return (-0.5 * z * z - log_std - _HALF_LOG_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over the last axis."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum(-1)


def gaussian_kl(mu_p, std_p, mu_q, std_q) -> torch.Tensor:
    """KL(N_p || N_q) for diagonal Gaussians, summed over the last axis."""
    return (torch.log(std_q / std_p) + (std_p**2 + (mu_p - mu_q) ** 2) / (2 * std_q**2) - 0.5).sum(-1)
