"""Algorithm 1 with tabular parameters (spec secs. 3 and 4): trajectories in, reward out.

Given D_1 .. D_{K+1}, one trajectory per successive learner policy (no rewards):
1. dynamics P_hat(s'|s,a) from transition counts pooled over all trajectories (the dynamics do
   not change while the learner learns); unvisited (s, a): uniform;
2. policies pi_k by regularised maximum likelihood: the MAP estimate under a symmetric Dirichlet
   prior, pi_k(a|s) = (N_k(s,a) + c) / (N_k(s) + A c), which like the paper's entropy bonus
   pulls unseen states to uniform, in closed form;
3. model-based divergence targets rho_k(s) = KL(pi_k(.|s) || pi_{k+1}(.|s)) (exact for tables),
   taken in expectation under P_hat;
4. consistency: one reward table r(s,a) and one potential f_k(s) per improvement minimising
     sum_k sum_{(s,a)} w_k(s,a) (alpha_m [ln pi_{k+1}(a|s) + gamma E_{P_hat}[rho_k(s')]]
                                   - r(s,a) - f_k(s) + gamma E_{P_hat}[f_k(s')])^2
     + reward_ridge ||r - alpha_m ln pi_{K+1}||^2 + potential_ridge sum_k ||f_k||^2,
   a linear least-squares problem solved exactly (the authors' code takes 200 Adam steps on
   the same objective). Weights: ``samples`` is Algorithm 1's sum over the pairs of D_k
   (w = N_k(s,a)); ``state`` (default) is min(N_k(s), N_{k+1}(s)) for every action of s whose
   dynamics were observed: the model-based target needs both policies at s, and with 1000
   pairs per policy it lifts the SPI observer from 3.4 to 5.0 (10 seeds).
   The ridge towards alpha_m ln pi_{K+1} is the paper's reward initialisation r = ln pi_phi
   (fitted on the last trajectory) turned into a prior: it decides the reward of unseen pairs.
``reward_form="state"`` fits r(s) instead of r(s, a) (sec. 4.3's state-only reward). It is
exact with exact policies, but fragile from trajectories: a state the consecutive policies do not
both visit (the -12 corner, once the learner avoids it) gets its reward from the prior alone,
while the state-action form still learns from the avoiding actions next to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.inversion import shaping_design
from lfl_nodes.core.soft_mdp import kl_rows
from lfl_nodes.core.trajectory import Trajectory


@dataclass
class TabularAlgorithm1Config:
    """Observer settings for the tabular Algorithm 1 (defaults: the paper's grid-world setting)."""

    alpha_m: float = 0.7  # the observer's model temperature (whatever the learner uses)
    gamma: float = 0.96  # discount of the grid world's soft MDP
    policy_prior: float = 0.1  # Dirichlet pseudo-count c of the policy MAP estimate
    reward_ridge: float = 1e-3  # pull of r towards alpha_m ln pi_{K+1} (decides unseen pairs)
    potential_ridge: float = 1e-6  # keeps the potentials unique (the shaping is a null space)
    reward_form: str = "state_action"  # state_action | state
    weighting: str = "state"  # state | samples (see fit_reward)
    # Refuse a fit whose dense arrays (the (S, A, S) dynamics, the least-squares system over the
    # K improvements) would take more than this many MiB: said before anything is allocated.
    max_fit_mib: int = 1024

    def __post_init__(self):
        if not self.alpha_m > 0 or not 0 <= self.gamma < 1:
            raise ValueError(f"alpha_m must be > 0 and gamma in [0, 1), got {self.alpha_m}, {self.gamma}")
        check_range(self, "policy_prior reward_ridge potential_ridge", 0)
        check_range(self, "max_fit_mib", 1)
        if self.reward_form not in ("state_action", "state") or self.weighting not in ("state", "samples"):
            raise ValueError(f"reward_form must be state_action | state and weighting state | samples, got "
                             f"{self.reward_form!r}, {self.weighting!r}")  # fmt: skip


@dataclass
class TabularRewardModel:
    reward: np.ndarray  # (S, A)
    potentials: np.ndarray  # (K, S)
    P_hat: np.ndarray  # (S, A, S)
    policies: np.ndarray  # (K + 1, S, A), fitted
    loss: float  # weighted mean squared consistency residual (the consistency loss)
    policy_indices: list[int]


def counts(traj: Trajectory, S: int, A: int) -> tuple[np.ndarray, np.ndarray]:
    """(N (S, A) visit counts, C (S, A, S) transition counts) of a discrete trajectory."""
    s = traj.observations[:, 0].astype(np.int64)
    a = traj.actions[:, 0].astype(np.int64)
    s2 = traj.next_observations[:, 0].astype(np.int64)
    N = np.bincount(s * A + a, minlength=S * A).reshape(S, A).astype(np.float64)
    C = np.bincount((s * A + a) * S + s2, minlength=S * A * S).reshape(S, A, S).astype(np.float64)
    return N, C


def estimate_dynamics(C: np.ndarray) -> np.ndarray:
    """P_hat from transition counts (S, A, S); rows with no data are uniform."""
    tot = C.sum(axis=2, keepdims=True)
    return np.where(tot > 0, C / np.maximum(tot, 1.0), 1.0 / C.shape[2])


def fit_policy(N: np.ndarray, prior: float) -> np.ndarray:
    """MAP policy under a symmetric Dirichlet(1 + prior) prior. N (S, A) -> (S, A)."""
    return (N + prior) / (N.sum(axis=1, keepdims=True) + prior * N.shape[1])


def fit_bytes(S: int, A: int, K: int, reward_form: str = "state_action") -> int:
    """About the most memory ``fit_reward`` holds at once, in bytes (float64): a few (S, A, S) arrays
    (pooled counts, one trajectory's, P_hat, the shaping design), the reward design and the
    least-squares system (at most K * S * A rows, with the regulariser's, and its copy in lstsq)."""
    nr = S * A if reward_form == "state_action" else S
    cols = nr + K * S
    return 8 * (4 * S * A * S + S * A * nr + 3 * (K * S * A + cols) * cols)


def fit_reward(trajectories: list[Trajectory], cfg: TabularAlgorithm1Config) -> TabularRewardModel:
    """Algorithm 1 on K + 1 >= 2 consecutive-policy trajectories of a discrete MDP."""
    trajectories, S, A = _checked_window(trajectories, cfg)
    N = np.empty((len(trajectories), S, A))  # (K+1, S, A)
    C = np.zeros((S, A, S))  # transitions pooled over every trajectory
    for k, t in enumerate(trajectories):
        N[k], c = counts(t, S, A)
        C += c
    P_hat = estimate_dynamics(C)
    pis = np.stack([fit_policy(n, cfg.policy_prior) for n in N])  # (K+1, S, A)
    K = len(trajectories) - 1
    log_pi = np.log(pis)
    rho = np.stack([kl_rows(pis[k], pis[k + 1]) for k in range(K)])  # (K, S)
    targets = cfg.alpha_m * (log_pi[1:] + cfg.gamma * np.einsum("sat,kt->ksa", P_hat, rho))  # (K, S, A)
    assert targets.shape == (K, S, A)

    # Unknowns x = [reward (S*A or S), f_1 .. f_K (S each)]; the rows of improvement k are scaled
    # by sqrt(w_k(s, a)); pairs with w = 0 give no row.
    if cfg.reward_form == "state_action":
        R_design = np.eye(S * A)
        r0 = cfg.alpha_m * log_pi[-1].reshape(-1)
    elif cfg.reward_form == "state":
        R_design = np.repeat(np.eye(S), A, axis=0)
        r0 = (cfg.alpha_m * log_pi[-1]).mean(axis=1)
    else:
        raise ValueError(f"reward_form must be state_action or state, got {cfg.reward_form!r}")
    nr = R_design.shape[1]
    weights = _improvement_weights(cfg, N, C)
    G = shaping_design(P_hat, cfg.gamma)  # (S*A, S)
    blocks, rhs = [], []
    for k, w in enumerate(np.sqrt(weights)):
        keep = w > 0
        row = np.zeros((keep.sum(), nr + K * S))
        row[:, :nr] = R_design[keep]
        row[:, nr + k * S : nr + (k + 1) * S] = G[keep]
        blocks.append(row * w[keep, None])
        rhs.append(targets[k].reshape(-1)[keep] * w[keep])
    reg = np.zeros((nr + K * S, nr + K * S))
    reg[np.arange(nr), np.arange(nr)] = np.sqrt(cfg.reward_ridge)
    reg[np.arange(nr, nr + K * S), np.arange(nr, nr + K * S)] = np.sqrt(cfg.potential_ridge)
    X = np.vstack([*blocks, reg])
    y = np.concatenate([*rhs, np.sqrt(cfg.reward_ridge) * r0, np.zeros(K * S)])
    x, *_ = np.linalg.lstsq(X, y, rcond=None)
    fit_rows = sum(b.shape[0] for b in blocks)
    resid = X[:fit_rows] @ x - y[:fit_rows]
    loss = float(resid @ resid / max(sum(float(w.sum()) for w in weights), 1.0))
    return TabularRewardModel(
        reward=(R_design @ x[:nr]).reshape(S, A),
        potentials=x[nr:].reshape(K, S),
        P_hat=P_hat,
        policies=pis,
        loss=loss,
        policy_indices=[int(t.policy_index) for t in trajectories],
    )


def _checked_window(trajectories: list[Trajectory], cfg: TabularAlgorithm1Config):
    """The trajectories in policy order and their (num_states, num_actions), checked: 2 or more,
    discrete, one size, a fit within cfg.max_fit_mib."""
    if len(trajectories) < 2:
        raise ValueError(f"need trajectories of at least 2 policies, got {len(trajectories)}")
    S, A = trajectories[0].num_states, trajectories[0].num_actions
    if S <= 0 or A <= 0 or any((t.num_states, t.num_actions) != (S, A) for t in trajectories):
        raise ValueError("tabular Algorithm 1 needs discrete trajectories with equal num_states/num_actions")
    need = fit_bytes(S, A, len(trajectories) - 1, cfg.reward_form)
    if need > cfg.max_fit_mib * 2**20:
        raise ValueError(f"tabular Algorithm 1 on {S} states x {A} actions and {len(trajectories) - 1} improvements "
                         f"needs about {need / 2**20:.0f} MiB, over max_fit_mib {cfg.max_fit_mib} (raise it, or fit "
                         f"on a window of fewer policies)")  # fmt: skip
    order = np.argsort([t.policy_index for t in trajectories], kind="stable")
    return [trajectories[i] for i in order], S, A


def _improvement_weights(cfg: TabularAlgorithm1Config, N: np.ndarray, C: np.ndarray) -> np.ndarray:
    """w_k(s, a) (K, S*A): each improvement's least-squares weight per pair, from the visit counts
    N (K+1, S, A) and the pooled transition counts C (S, A, S)."""
    K, A = N.shape[0] - 1, N.shape[2]
    if cfg.weighting == "state":
        seen = (C.sum(axis=2) > 0).reshape(-1)  # P_hat(.|s,a) is estimated
        visits = N.sum(axis=2)  # (K+1, S)
        return np.stack([np.repeat(np.minimum(visits[k], visits[k + 1]), A) * seen for k in range(K)])
    if cfg.weighting == "samples":
        return N[:K].reshape(K, -1)
    raise ValueError(f"weighting must be state or samples, got {cfg.weighting!r}")


def model_tensors(model: TabularRewardModel, cfg: TabularAlgorithm1Config):
    """(reward tensors, architecture, cloned-last-policy tensors, its architecture, losses) for a checkpoint."""
    S, A = model.reward.shape
    arch = {"kind": "tabular", "num_states": S, "num_actions": A, "alpha_m": cfg.alpha_m, "gamma": cfg.gamma,
            "reward_form": cfg.reward_form, "improvements": int(model.potentials.shape[0])}  # fmt: skip
    policy_arch = {"kind": "tabular_policy", "num_states": S, "num_actions": A}
    return (
        {"reward": model.reward, "potentials": model.potentials},
        arch,
        {"policy": model.policies[-1]},
        policy_arch,
        {"consistency": model.loss},
    )
