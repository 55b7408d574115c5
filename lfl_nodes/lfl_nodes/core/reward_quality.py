"""Reward quality measured directly: Pearson correlation between a learned reward's return and the
true return over trajectory segments (as SSRR, Chen et al. 2020, and D-REX report it).

A learned reward r' = c r + gamma f(s') - f(s) (Algorithm 1 recovers r up to such shaping) has a
segment return c R + gamma^L f(s_L) - f(s_0): the shaping telescopes to its ends but does not vanish,
so the correlation falls below 1 unless ``potential`` (f, when known) is passed to take it out. The
deployed reward of Algorithm 1 is r_phi alone (its shaping networks f_k are discarded), so what is
reported for it is the correlation of the reward PPO actually trains on.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

Episode = dict[str, np.ndarray]


def draw_segments(episodes: list[Episode], n: int, min_steps: int, max_steps: int, rng: np.random.Generator
                  ) -> list[tuple[int, int, int]]:  # fmt: skip
    """n (episode, start, length) segments: an episode drawn uniformly, a length uniform in
    [min_steps, max_steps] cut to the episode's, a start uniform where the segment fits."""
    out = []
    for _ in range(n):
        e = int(rng.integers(len(episodes)))
        T = len(episodes[e]["rewards"])
        length = min(int(rng.integers(min_steps, max_steps + 1)), T)
        out.append((e, int(rng.integers(T - length + 1)), length))
    return out


def segment_returns(episodes: list[Episode], segments: list[tuple[int, int, int]],
                    reward_fn: Callable | None = None, gamma: float = 1.0,
                    potential: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """The gamma-discounted return of each segment under ``reward_fn(obs, act, next_obs)`` (None: the
    true rewards), minus the telescoped shaping gamma^L f(s_L) - f(s_0) when ``potential`` is given."""
    cache: dict[int, np.ndarray] = {}
    out = np.zeros(len(segments))
    for i, (e, start, length) in enumerate(segments):
        ep = episodes[e]
        if e not in cache:
            cache[e] = ep["rewards"] if reward_fn is None else np.asarray(
                reward_fn(ep["observations"], ep["actions"], ep["next_observations"]), np.float64)  # fmt: skip
        r = cache[e][start : start + length]
        out[i] = float(np.sum(r * gamma ** np.arange(length)))
        if potential is not None:
            f0 = potential(ep["observations"][start : start + 1])[0]
            fL = potential(ep["next_observations"][start + length - 1 : start + length])[0]
            out[i] -= gamma**length * fL - f0
    return out


def return_correlation(episodes: list[Episode], segments: list[tuple[int, int, int]], reward_fn: Callable,
                       gamma: float = 1.0, potential: Callable | None = None, per_step: bool = False
                       ) -> float:  # fmt: skip
    """Pearson correlation of predicted and true segment returns (nan when either is constant, or
    over fewer than 3 distinct segments, where it is +-1 whatever the reward: e.g. segments no
    shorter than the episodes are whole episodes). ``per_step``: of the returns divided by the
    segments' lengths. Over segments of different lengths, any reward whose mean is not 0
    correlates with the true return through the lengths alone; per step, that part is gone."""
    if len(set(segments)) < 3:
        return float("nan")
    pred = segment_returns(episodes, segments, reward_fn, gamma, potential)
    true = segment_returns(episodes, segments, None, gamma)
    if per_step:
        lengths = np.array([s[2] for s in segments], np.float64)
        pred, true = pred / lengths, true / lengths
    if np.ptp(pred) == 0 or np.ptp(true) == 0:
        return float("nan")
    return float(stats.pearsonr(pred, true).statistic)
