"""Preferences from time order (T-REX's learner-progress variant, Brown et al., ICML 2019): of two
snippets from observed policies k < l, the one from l is preferred, and it starts no earlier in
its episode than the other, so that "later in the episode" is not what separates the pair. Drawn
for the trex_time rival and for Algorithm 1's optional ranking term (``rank_weight``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfl_nodes.core.trajectory import Trajectory


@dataclass
class _Stream:
    """One trajectory's steps as rows of the pooled state array, with where each can start a snippet."""

    rank: int  # policy order: a higher rank is preferred
    rows: np.ndarray  # (T,) row index into the pooled states
    ep_time: np.ndarray  # (T,) steps since the episode began (-1 where not known)
    room: np.ndarray  # (T,) steps left in the episode from here, this one included


def _stream(t: Trajectory, rank: int, first_row: int) -> _Stream:
    T = t.num_steps
    ends = np.flatnonzero(t.terminated | t.truncated)
    starts = np.concatenate([[0], ends + 1])
    stops = np.concatenate([ends + 1, [T]])
    ep_time, room = np.full(T, -1), np.zeros(T, int)
    for i, (a, b) in enumerate(zip(starts, stops, strict=True)):
        if a >= b:
            continue
        room[a:b] = np.arange(b - a, 0, -1)
        # The stream's first episode began before the recording did (its time is unknown), unless the
        # stream holds no episode start at all: then positions stand in for episode time.
        if i > 0 or len(ends) == 0:
            ep_time[a:b] = np.arange(b - a)
    return _Stream(rank, first_row + np.arange(T), ep_time, room)


def _fitting(s: _Stream, ok: np.ndarray, L: int) -> np.ndarray:
    """Indices where ``ok`` and a whole snippet of L steps fits in the episode; where none fits, all ``ok``."""
    whole = np.flatnonzero(ok & (s.room >= L))
    return whole if len(whole) else np.flatnonzero(ok)


def preference_pairs(trajectories: list[Trajectory], n: int, snippet_steps: int, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """n pairs of snippets over the pooled states of ``trajectories`` (in list order):
    (n, 2, L) row indices (second snippet preferred: its policy is later and it starts no earlier in
    its episode) and (n, L) a 0/1 mask (both snippets of a pair have the same length <= L)."""
    streams, first = [], 0
    for t in trajectories:
        streams.append(_stream(t, t.policy_index, first))
        first += t.num_steps
    ranks = sorted({s.rank for s in streams})
    if len(ranks) < 2:
        raise ValueError("T-REX needs trajectories of at least 2 policies")
    L = snippet_steps
    idx, mask = np.zeros((n, 2, L), np.int64), np.zeros((n, L), np.float32)
    made, tries = 0, 0
    while made < n:
        tries += 1
        if tries > 50 * n:
            raise ValueError("cannot draw T-REX pairs: no episode holds a snippet whose time is known")
        lo, hi = sorted(rng.choice(len(ranks), 2, replace=False))
        a = streams[rng.choice([i for i, s in enumerate(streams) if s.rank == ranks[lo]])]
        b = streams[rng.choice([i for i, s in enumerate(streams) if s.rank == ranks[hi]])]
        known_a = _fitting(a, a.ep_time >= 0, L)
        if not len(known_a):
            continue
        i = rng.choice(known_a)
        later = _fitting(b, b.ep_time >= a.ep_time[i], L)
        if not len(later):
            continue
        j = rng.choice(later)
        length = int(min(L, a.room[i], b.room[j]))
        idx[made, 0, :length] = a.rows[i : i + length]
        idx[made, 1, :length] = b.rows[j : j + length]
        mask[made, :length] = 1.0
        made += 1
    return idx, mask
