"""Scoring with the TRUE reward (never used for learning by the observer).

Grid world: J(pi) = soft value of the start state; the observer's policy is the soft-optimal
policy of the recovered reward under the true dynamics, at the learner's temperature.
"""

from __future__ import annotations

import numpy as np

from lfl_nodes.core.gridworld import GridWorld
from lfl_nodes.core.soft_mdp import score, soft_value_iteration


def grid_score(world: GridWorld, pi: np.ndarray) -> float:
    """J(pi) under the true reward."""
    return score(world.P, world.r, pi, world.alpha, world.gamma, world.start)


def grid_observer_policy(world: GridWorld, reward: np.ndarray) -> np.ndarray:
    """Soft-optimal policy of ``reward`` (S, A) under the true dynamics at the world's alpha."""
    return soft_value_iteration(world.P, reward, world.alpha, world.gamma)[1]


def grid_observer_score(world: GridWorld, reward: np.ndarray) -> float:
    """True score of the observer that acts soft-optimally on ``reward``."""
    return grid_score(world, grid_observer_policy(world, reward))


def grid_ceiling(world: GridWorld, alpha_m: float) -> float:
    """Best score an observer with model temperature alpha_m can reach with a perfect inversion.

    Inverting with alpha_m recovers (alpha_m / alpha) r up to shaping; acting soft-optimally on it
    at temperature alpha is acting at temperature alpha^2 / alpha_m on r, which is not the
    alpha-soft optimum unless alpha_m = alpha.
    """
    return grid_observer_score(world, (alpha_m / world.alpha) * world.r)


def normalized_score(j_obs: float, j_first: float, j_last: float) -> float:
    """(J_obs - J_first) / (J_last - J_first): 0 = the learner's first observed policy, 1 = its last."""
    return (j_obs - j_first) / (j_last - j_first)
