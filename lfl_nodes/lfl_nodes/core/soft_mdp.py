"""Entropy-regularised (soft) MDP tools for tabular problems (spec sec. 2).

Shapes: P (S, A, S) with P[s, a, s'] = P(s'|s, a); r (S, A); pi (S, A) rows summing to 1.
All functions are vectorised over states and actions.
"""

from __future__ import annotations

import numpy as np


def logsumexp(z: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    """Stable log-sum-exp (numpy has none; scipy would be a dependency for three lines)."""
    m = np.max(z, axis=axis, keepdims=True)
    out = m + np.log(np.sum(np.exp(z - m), axis=axis, keepdims=True))
    return out if keepdims else np.squeeze(out, axis=axis)


def log_policy(pi: np.ndarray) -> np.ndarray:
    """ln pi with ln 0 = -inf kept out of 0 * ln 0 terms by the callers."""
    with np.errstate(divide="ignore"):
        return np.log(pi)


def _entropy_term(pi: np.ndarray, alpha: float) -> np.ndarray:
    """sum_a pi(a|s) (-alpha ln pi(a|s)), with 0 ln 0 = 0. Shape (S,)."""
    return -alpha * np.sum(np.where(pi > 0, pi * log_policy(pi), 0.0), axis=1)


def soft_policy_evaluation(P: np.ndarray, r: np.ndarray, pi: np.ndarray, alpha: float, gamma: float):
    """Exact soft value of pi: solve (I - gamma P_pi) v = r_pi + alpha H(pi). Returns (v (S,), Q (S, A)).

    Q(s,a) = r(s,a) + gamma E_{s'}[v(s')], v(s) = sum_a pi(a|s) [Q(s,a) - alpha ln pi(a|s)].
    """
    S = P.shape[0]
    P_pi = np.einsum("sa,sat->st", pi, P)
    b = np.sum(pi * r, axis=1) + _entropy_term(pi, alpha)
    v = np.linalg.solve(np.eye(S) - gamma * P_pi, b)
    return v, r + gamma * P @ v


def soft_q(P, r, pi, alpha, gamma) -> np.ndarray:
    """Soft Q-function of pi, shape (S, A)."""
    return soft_policy_evaluation(P, r, pi, alpha, gamma)[1]


def softmax_policy(Q: np.ndarray, alpha: float) -> np.ndarray:
    """pi(a|s) proportional to exp(Q(s,a)/alpha), computed stably."""
    z = Q / alpha
    return np.exp(z - logsumexp(z, axis=1, keepdims=True))


def soft_policy_improvement(P, r, pi, alpha, gamma) -> np.ndarray:
    """SPI(pi) = softmax(Q^pi / alpha)."""
    return softmax_policy(soft_q(P, r, pi, alpha, gamma), alpha)


def soft_bellman_backup(P, r, Q, alpha, gamma) -> np.ndarray:
    """One step of soft value iteration: r + gamma E_{s'}[alpha logsumexp(Q(s',.)/alpha)]."""
    v = alpha * logsumexp(Q / alpha, axis=1)
    return r + gamma * P @ v


def soft_value_iteration(P, r, alpha, gamma, tol: float = 1e-12, max_iter: int = 100_000):
    """Optimal soft Q and policy by iterating the soft Bellman backup to ``tol`` (sup norm)."""
    Q = np.zeros_like(r, dtype=np.float64)
    for _ in range(max_iter):
        Q_new = soft_bellman_backup(P, r, Q, alpha, gamma)
        if np.max(np.abs(Q_new - Q)) < tol:
            Q = Q_new
            break
        Q = Q_new
    else:
        raise RuntimeError(f"soft value iteration did not reach tol={tol} in {max_iter} iterations")
    return Q, softmax_policy(Q, alpha)


def score(P, r, pi, alpha, gamma, start: int) -> float:
    """J(pi): the soft value of the start state (the paper's grid-world score)."""
    return float(soft_policy_evaluation(P, r, pi, alpha, gamma)[0][start])


def kl_rows(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """KL(p(.|s) || q(.|s)) per state, shape (S,); 0 ln 0 = 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return terms.sum(axis=1)
