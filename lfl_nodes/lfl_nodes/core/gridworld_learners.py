"""The four grid-world learners of Table 2 (spec sec. 4), each a generator of improving policies.

K is the number of observed improvements, so a learner yields K + 1 policies pi_1 .. pi_{K+1}
(pi_1 uniform), each with the one trajectory of ``trajectory_length`` (s, a, s') it produced.
With K = 3, SPI's last policy scores 4.179, the paper's 4.18 for SPI: that fixes the convention.

Settings the paper does not give, and our choices (documented in docs/results/gridworld.md):
- svi: relaxed soft value iteration on the learner's own model. After each trajectory the learner
  re-estimates the dynamics and the reward from every transition it has seen so far (counts and
  observed rewards; a pair it never tried stays put and pays 0) and takes one step
  Q <- Q + eta (T_hat Q - Q) with ``svi_step`` eta = 0.25, pi_k = softmax(Q_k / alpha), Q_1 = 0.
  Why not plain SVI (eta = 1, true model): its policies do not improve monotonically (the score
  climbs to 3.7 after 6 backups, falls to 0.9 after 12, ends at 5.38 after 20), so it is not the
  "sequence of improving policies" LfL inverts. Every eta from 0.25 to 0.4 improves (on its own
  model, from the second policy on); which of them is a choice, and we calibrate it like SPI's K
  and the random mixtures: eta = 0.25 puts the K = 20 policy at 3.49, the paper's SVI 3.59.
- qlearning: soft Q-learning from sampled transitions only. pi_k = softmax(Q_k / alpha) acts for
  one trajectory; Q is then updated, transition by transition, on exactly that trajectory with
  the soft target r + gamma alpha logsumexp(Q(s')/alpha) and step size ``q_lr`` = 0.5,
  ``q_passes`` = 3 times. The learner never sees the model. Q starts at 0 (pi_1 uniform).
  Over 20 seeds its last policy scores 3.9 +- 1.6 (paper: 3.99 +- 0.88); it converges within
  about 10 of its 51 policies, then stays put.
- random: 15 interpolation coefficients drawn uniformly in (0, 1) and sorted; policy k is the
  mixture (1 - t_k) pi_uniform + t_k pi_*; the observer sees the uniform policy and the first
  K = 10 mixtures. (A geometric interpolation reaches 5.2 by t = 0.6, far from the paper's
  1.76 +- 2.64; the linear mixture gives scores of that order.)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lfl_nodes.core.algorithm1_tabular import counts
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.gridworld import GridWorld, sample_trajectory
from lfl_nodes.core.soft_mdp import (
    soft_bellman_backup,
    soft_policy_improvement,
    soft_value_iteration,
    softmax_policy,
)
from lfl_nodes.core.trajectory import Trajectory

LEARNERS = ("spi", "svi", "qlearning", "random")
DEFAULT_K = {"spi": 3, "svi": 20, "qlearning": 50, "random": 10}


@dataclass
class GridLearnerConfig:
    """Grid-world learner settings (defaults: the paper's Table 2 setting)."""

    learner: str = "spi"  # spi | svi | qlearning | random
    improvements: int = 0  # K observed improvements; 0 = the paper's K for this learner
    trajectory_length: int = 1000  # (s, a, s') pairs observed per policy
    q_lr: float = 0.5  # qlearning step size (deterministic dynamics tolerate a large one)
    q_passes: int = 3  # qlearning sweeps over each trajectory
    q_init: float = 0.0  # qlearning initial Q (optimism drives exploration)
    svi_step: float = 0.25  # svi: eta in Q <- Q + eta (T Q - Q); 1 = plain soft value iteration
    svi_model: str = "experience"  # svi: experience (estimated from own transitions) | true
    random_points: int = 15  # random: interpolation points between uniform and optimal
    seed: int = 0  # seeds the sampled trajectories and qlearning

    def __post_init__(self):
        self.k()  # the learner's name
        if self.improvements < 0 or self.trajectory_length < 1 or self.q_passes < 1 or self.random_points < 1:
            raise ValueError("improvements must be >= 0; trajectory_length, q_passes and random_points >= 1")
        if not (0 < self.q_lr <= 1 and 0 < self.svi_step <= 1):
            raise ValueError(f"q_lr and svi_step must be in (0, 1], got {self.q_lr}, {self.svi_step}")
        check_range(self, "seed", 0)
        if not math.isfinite(self.q_init):
            raise ValueError(f"q_init must be finite, got {self.q_init}")
        if self.svi_model not in ("experience", "true"):
            raise ValueError(f"svi_model must be experience or true, got {self.svi_model!r}")

    def k(self) -> int:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        return self.improvements or DEFAULT_K[self.learner]


@dataclass
class LearnerStep:
    policy_index: int  # 0 = initial policy
    policy: np.ndarray  # (S, A)
    trajectory: Trajectory


def run_learner(world: GridWorld, cfg: GridLearnerConfig) -> Iterator[LearnerStep]:
    """Yield the K + 1 observed policies in order, each with the trajectory it produced."""
    rng = np.random.default_rng(cfg.seed)
    K = cfg.k()
    S, A = world.num_states, world.num_actions
    uniform = np.full((S, A), 1.0 / A)

    def step(k: int, pi: np.ndarray) -> LearnerStep:
        traj = sample_trajectory(world.P, pi, cfg.trajectory_length, rng, world.start, policy_index=k)
        return LearnerStep(k, pi, traj)

    if cfg.learner == "spi":
        pi = uniform
        for k in range(K + 1):
            yield step(k, pi)
            pi = soft_policy_improvement(world.P, world.r, pi, world.alpha, world.gamma)
    elif cfg.learner == "svi":
        Q = np.zeros((S, A))
        C = np.zeros((S, A, S))  # transition counts over all of the learner's own trajectories
        reward_sum = np.zeros((S, A))
        for k in range(K + 1):
            s = step(k, softmax_policy(Q, world.alpha))
            yield s
            if cfg.svi_model == "true":
                P, r = world.P, world.r
            else:
                P, r = _experience_model(s.trajectory, world, C, reward_sum)
            Q += cfg.svi_step * (soft_bellman_backup(P, r, Q, world.alpha, world.gamma) - Q)
    elif cfg.learner == "qlearning":
        Q = np.full((S, A), cfg.q_init)
        for k in range(K + 1):
            s = step(k, softmax_policy(Q, world.alpha))
            yield s
            _soft_q_learning(Q, s.trajectory, world, cfg.q_lr, cfg.q_passes)
    else:
        _, pi_star = soft_value_iteration(world.P, world.r, world.alpha, world.gamma)
        t = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 1.0, cfg.random_points))])
        for k in range(K + 1):
            yield step(k, (1.0 - t[k]) * uniform + t[k] * pi_star)


def _experience_model(traj: Trajectory, world: GridWorld, C: np.ndarray, reward_sum: np.ndarray):
    """Add the trajectory to the learner's counts (in place); return its (P_hat, r_hat).
    Pairs it never tried: stay in place, reward 0 (what the learner knows: nothing)."""
    S, A = world.num_states, world.num_actions
    C += counts(traj, S, A)[1]
    s = traj.observations[:, 0].astype(np.int64)
    a = traj.actions[:, 0].astype(np.int64)
    np.add.at(reward_sum, (s, a), world.r[s, a])  # the learner's own reward signal
    n = C.sum(axis=2)
    P = np.where(n[..., None] > 0, C / np.maximum(n, 1.0)[..., None], np.eye(S)[:, None, :])
    r = np.where(n > 0, reward_sum / np.maximum(n, 1.0), 0.0)
    return P, r


def _soft_q_learning(Q: np.ndarray, traj: Trajectory, world: GridWorld, lr: float, passes: int) -> None:
    """In-place soft Q-learning over the trajectory's transitions. The true reward is the learner's
    own signal (the observer never receives it). Sequential by definition: each update changes
    the target of the next, so this loop cannot be vectorised."""
    s = traj.observations[:, 0].astype(np.int64).tolist()
    a = traj.actions[:, 0].astype(np.int64).tolist()
    s2 = traj.next_observations[:, 0].astype(np.int64).tolist()
    r = world.r[s, a].tolist()
    alpha, gamma = world.alpha, world.gamma
    q = Q.tolist()  # plain floats: ~20x faster than numpy scalars for 4-element rows
    for _ in range(passes):
        for t in range(len(s)):
            row = q[s2[t]]
            m = max(row)
            v = m + alpha * math.log(sum(math.exp((x - m) / alpha) for x in row))
            q[s[t]][a[t]] += lr * (r[t] + gamma * v - q[s[t]][a[t]])
    Q[:] = q
