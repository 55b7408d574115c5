"""Step 4 of Algorithm 1, consistency: fit r_phi and one shaping network f_psi_k per improvement
so that r_phi(s, a) + f_k(s) - gamma f_k(s') matches each improvement's target on D_k."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from lfl_nodes.core.policy_fits import BatchedMLP, Sampler, StopCheck, fit_loop
from lfl_nodes.core.preferences import preference_pairs
from lfl_nodes.core.reward_model import RewardNet

if TYPE_CHECKING:
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.observed import Observed


def fit_consistency(obs: Observed, s_last: torch.Tensor, target: torch.Tensor, reward: RewardNet,
                       cfg: Algorithm1Config, should_stop: StopCheck) -> tuple[float, float]:  # fmt: skip
    """Fit r_phi and one shaping network per improvement to the targets (plus ``cfg.rank_weight``
    times the ranking term); returns the final consistency and ranking losses (NaN: no ranking).
    All states on the last policy's normalisation (the reward model's)."""
    K, d, a_dim = obs.K, s_last.shape[-1], obs.acts.shape[-1]
    last = obs.norms[-1]
    # f_k(s') needs no pass of its own where s' is the next row's s (all but the episode ends).
    s_both, s2_index = _states_and_successors(
        [last.normalize(t.observations, obs.clip) for t in obs.trajectories[:K]],
        [last.normalize(t.next_observations, obs.clip) for t in obs.trajectories[:K]],
        rows=s_last.shape[1],
    )
    s_both, s2_index = s_both.to(obs.device), s2_index.to(obs.device)
    shaping = BatchedMLP(K, [d, cfg.shaping_hidden, 1]).to(obs.device)
    acts_K, mk, live = obs.acts[:K], obs.mask[:K], obs.live
    denom = mk.sum(1)
    B = s_last.shape[1]
    sample = Sampler(B, cfg.batch_pairs, cfg.seed + 2, obs.device)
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

    rank = _RankTerm(obs, cfg) if cfg.rank_weight > 0 else None
    final = {"consistency": torch.tensor(float("nan")), "rank": torch.tensor(float("nan"))}

    def loss():  # keeps the last terms as tensors: no device sync per step
        final["consistency"] = c = consistency()
        if rank is None:
            return c
        final["rank"] = r = rank(reward)
        return c + cfg.rank_weight * r

    params = list(reward.parameters()) + list(shaping.parameters())
    fit_loop(params, loss, cfg.consistency_steps, cfg.learning_rate, should_stop)
    return float(final["consistency"].detach()), float(final["rank"].detach())


class _RankTerm:
    """The Bradley-Terry loss of r_phi's summed rewards on time-order snippet pairs of all K + 1
    observed policies (the later policy's snippet preferred), a minibatch of pairs per call."""

    POOL = 4000  # pairs drawn once; each step takes cfg.rank_pairs of them

    def __init__(self, obs: Observed, cfg: Algorithm1Config):
        last = obs.norms[-1]
        states = np.concatenate([last.normalize(t.observations, obs.clip) for t in obs.trajectories])
        self.states = torch.as_tensor(states, dtype=torch.float32, device=obs.device)
        actions = np.concatenate([t.actions for t in obs.trajectories])
        self.actions = torch.as_tensor(actions, dtype=torch.float32, device=obs.device)
        idx, mask = preference_pairs(obs.trajectories, self.POOL, cfg.rank_snippet_steps,
                                     np.random.default_rng(cfg.seed + 3))  # fmt: skip
        self.idx, self.mask = torch.as_tensor(idx, device=obs.device), torch.as_tensor(mask, device=obs.device)
        self.sample = Sampler(self.POOL, cfg.rank_pairs, cfg.seed + 4, obs.device)

    def __call__(self, reward: RewardNet) -> torch.Tensor:
        b = self.sample()
        rows, m = self.idx[b], self.mask[b]  # (n, 2, L), (n, L)
        d, a_dim = self.states.shape[1], self.actions.shape[1]
        r = reward(self.states[rows].reshape(1, -1, d), self.actions[rows].reshape(1, -1, a_dim)).reshape(rows.shape)
        z = (r * m[:, None]).sum(-1)
        return torch.nn.functional.softplus(z[:, 0] - z[:, 1]).mean()  # -ln P(later preferred)


def _states_and_successors(obs: list[np.ndarray], next_obs: list[np.ndarray], rows: int = 0
                           ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(K, B + E, d) states: each trajectory's s, padded to B = max(B_k, rows), then the E
    successors s' that are not the next row's s; and the (K, B) index of every s' in it."""
    B = max(rows, *(o.shape[0] for o in obs))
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
