"""The paper's 5x5 grid world (spec sec. 4): dynamics, reward, and trajectory sampling.

State index 5 * row + col, start (0, 0). Actions down, up, left, right; deterministic; a move into
the border stays put. Reward depends on the current state only. In the reset cells (4, 4) and the
centre (2, 2) every action sends the agent to (0, 0) (the cell's reward is still collected).
A continuing task: no episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfl_nodes.core.trajectory import Trajectory

SIZE = 5
ACTIONS = ("down", "up", "left", "right")
_MOVES = {"down": (1, 0), "up": (-1, 0), "left": (0, -1), "right": (0, 1)}
ALPHA = 0.3  # learner temperature
GAMMA = 0.96


def cell(row: int, col: int) -> int:
    return SIZE * row + col


@dataclass(frozen=True)
class GridWorld:
    P: np.ndarray  # (S, A, S)
    r: np.ndarray  # (S, A)
    start: int = 0
    alpha: float = ALPHA
    gamma: float = GAMMA

    @property
    def num_states(self) -> int:
        return self.P.shape[0]

    @property
    def num_actions(self) -> int:
        return self.P.shape[1]

    @property
    def next_state(self) -> np.ndarray:
        """(S, A) successor table (the dynamics are deterministic)."""
        return self.P.argmax(axis=2)


def make_gridworld() -> GridWorld:
    S, A = SIZE * SIZE, len(ACTIONS)
    reward = np.full(S, -1.0)
    reward[cell(4, 4)] = 10.0
    reward[cell(0, 4)] = -12.0
    reward[cell(4, 0)] = 0.0
    resets = {cell(4, 4), cell(2, 2)}
    P = np.zeros((S, A, S))
    for row in range(SIZE):
        for col in range(SIZE):
            s = cell(row, col)
            for a, name in enumerate(ACTIONS):
                if s in resets:
                    P[s, a, cell(0, 0)] = 1.0
                    continue
                dr, dc = _MOVES[name]
                nr, nc = row + dr, col + dc
                if not (0 <= nr < SIZE and 0 <= nc < SIZE):
                    nr, nc = row, col
                P[s, a, cell(nr, nc)] = 1.0
    return GridWorld(P=P, r=np.repeat(reward[:, None], A, axis=1), start=cell(0, 0))


def sample_trajectory(
    P: np.ndarray, pi: np.ndarray, length: int, rng: np.random.Generator, start: int = 0, policy_index: int = 0
) -> Trajectory:
    """One continuing trajectory of ``length`` (s, a, s') from ``start`` under pi (no episodes).

    Sampling is sequential by nature (each state depends on the last); inverse-CDF draws keep
    each step to a couple of array lookups.
    """
    S, A = pi.shape
    cum_pi = np.cumsum(pi, axis=1)
    cum_P = np.cumsum(P, axis=2)
    u = rng.random((length, 2))
    states = np.empty(length + 1, dtype=np.int64)
    actions = np.empty(length, dtype=np.int64)
    states[0] = start
    for t in range(length):
        s = states[t]
        a = min(int(np.searchsorted(cum_pi[s], u[t, 0], side="right")), A - 1)
        actions[t] = a
        states[t + 1] = min(int(np.searchsorted(cum_P[s, a], u[t, 1], side="right")), S - 1)
    f = np.float32
    return Trajectory(
        observations=states[:-1, None].astype(f),
        next_observations=states[1:, None].astype(f),
        actions=actions[:, None].astype(f),
        terminated=np.zeros(length, bool),
        truncated=np.zeros(length, bool),
        policy_index=policy_index,
        num_states=S,
        num_actions=A,
    )
