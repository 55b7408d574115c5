"""The observed data of Algorithm 1: K + 1 policies' trajectories as padded tensors on the fit's
device, each policy's observations on the normalisation that policy ran with."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.trajectory import Trajectory


def _norms(trajectories: list[Trajectory], given: bool = False) -> list[RunningMeanStd]:
    """Each policy's own normalisation. A learner that sent none ran on raw observations: then one
    standardisation by the observed states' own mean and variance, shared by all policies, so that
    clip_obs clips at 10 std instead of cutting raw values (HalfCheetah's velocities pass 10).
    ``given``: the learner's real policies are used, which ran on raw observations: identity."""
    out, pooled = [], None
    for t in trajectories:
        if t.norm is not None:
            out.append(t.norm)
        elif given:
            out.append(RunningMeanStd.of(np.zeros(t.obs_dim), np.ones(t.obs_dim) - 1e-8, 1e-4))
        else:
            if pooled is None:
                x = np.concatenate([u.observations for u in trajectories]).astype(np.float64)
                pooled = RunningMeanStd.of(x.mean(0), x.var(0), float(len(x)))
            out.append(RunningMeanStd.of(pooled.mean, pooled.var, pooled.count))
    return out


def _stack(arrays: list[np.ndarray], device: torch.device | None = None, rows: int = 0
           ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """Pad (B_k, d) arrays to (n, B, d), B = max(B_k, rows), and return the (n, B) validity mask."""
    B = max(rows, *(a.shape[0] for a in arrays))
    out = np.zeros((len(arrays), B, arrays[0].shape[1]), np.float32)
    mask = np.zeros((len(arrays), B), np.float32)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = a
        mask[i, : a.shape[0]] = 1.0
    out_t, mask_t = torch.as_tensor(out), torch.as_tensor(mask)
    return (out_t, mask_t) if device is None else (out_t.to(device), mask_t.to(device))


@dataclass
class Observed:
    """The K + 1 trajectories as padded tensors on the fit's device."""

    trajectories: list[Trajectory]
    norms: list[RunningMeanStd]  # each policy's own normalisation
    own_obs: torch.Tensor  # (K + 1, B, d): D_k on pi_k's normalisation
    acts: torch.Tensor  # (K + 1, B, a)
    mask: torch.Tensor  # (K + 1, B)
    live: torch.Tensor  # (K, B): 0 where s' of D_k is terminal
    clip: float
    device: torch.device

    @property
    def K(self) -> int:
        return len(self.trajectories) - 1

    def normalized(self, which: str, norm_of, first: int = 0, last: int | None = None) -> torch.Tensor:
        """``which`` (observations | next_observations) of trajectories first..last - 1, each
        normalised with ``norm_of(k)``'s statistics, as a padded (n, B, d) tensor."""
        ks = range(first, self.K + 1 if last is None else last)
        arrays = [norm_of(k).normalize(getattr(self.trajectories[k], which), self.clip) for k in ks]
        return _stack(arrays, self.device, rows=self.mask.shape[1])[0]


def fit_bytes(lengths: list[int], obs_dim: int, act_dim: int, cfg) -> int:
    """About the most memory a neural fit holds, in bytes: every policy padded to the longest
    trajectory, a few float32 copies of its observations (each normalisation the targets need) and
    actions, and the hidden layers' activations over all of them (measured within 30 % on
    HalfCheetah, Ant and Pendulum sizes)."""
    rows = len(lengths) * max(lengths)
    return rows * (8 * (2 * obs_dim + act_dim) + 4 * (cfg.policy_hidden + cfg.shaping_hidden))


def observe(trajectories: list[Trajectory], cfg, device: torch.device, given: bool = False
             ) -> Observed:  # fmt: skip
    lengths = [len(t.observations) for t in trajectories]
    need = fit_bytes(lengths, trajectories[0].obs_dim, trajectories[0].act_dim, cfg)
    if need > cfg.max_fit_mib * 2**20:
        raise ValueError(f"neural Algorithm 1 on {len(lengths)} policies padded to {max(lengths)} steps each (the "
                         f"longest trajectory; the shortest has {min(lengths)}) needs about {need / 2**20:.0f} MiB, "
                         f"over max_fit_mib {cfg.max_fit_mib} (raise it, or fit on evener trajectories)")  # fmt: skip
    norms = _norms(trajectories, given)
    own, mask = _stack([nm.normalize(t.observations, cfg.clip_obs) for nm, t in zip(norms, trajectories, strict=True)],
                       device)  # fmt: skip
    acts, _ = _stack([t.actions for t in trajectories], device)
    term = _stack([t.terminated[:, None].astype(np.float32) for t in trajectories[:-1]], device, mask.shape[1])[0]
    term = term[..., 0]
    return Observed(trajectories, norms, own, acts, mask, 1.0 - term, cfg.clip_obs, device)
