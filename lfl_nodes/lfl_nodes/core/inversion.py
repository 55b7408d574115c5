"""Inverting a soft policy improvement (spec sec. 2; paper Theorem 2 and sec. 4.3).

Shapes: P (S, A, S); policies (S, A); rewards (S, A).
"""

from __future__ import annotations

import numpy as np

from lfl_nodes.core.soft_mdp import kl_rows, log_policy


def r_bar(P: np.ndarray, pi_1: np.ndarray, pi_2: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """Theorem 2: if pi_2 = SPI(pi_1) under r, then
    r_bar(s,a) = alpha ln pi_2(a|s) + alpha gamma E_{s'~P(.|s,a)}[KL(pi_1(.|s') || pi_2(.|s'))]
    equals r up to a shaping, so it has the same soft-optimal policy. Shape (S, A)."""
    return alpha * log_policy(pi_2) + alpha * gamma * P @ kl_rows(pi_1, pi_2)


def shaping_design(P: np.ndarray, gamma: float) -> np.ndarray:
    """Matrix G (S*A, S) with (G f)[(s,a)] = f(s) - gamma E_{s'~P(.|s,a)}[f(s')]: a potential's shaping."""
    S, A, _ = P.shape
    G = -gamma * P.reshape(S * A, S)
    G[np.arange(S * A), np.repeat(np.arange(S), A)] += 1.0
    return G


def state_only_reward(r_bar_sa: np.ndarray, P: np.ndarray, gamma: float):
    """Sec. 4.3: fit R(s) and a potential f(s) minimising
    sum_{s,a} (r_bar(s,a) - R(s) - f(s) + gamma E_{s'}[f(s')])^2.

    Solved in closed form by linear least squares (exact: the problem is a linear regression;
    ``lstsq`` returns the minimum-norm solution of the rank-deficient system). Under deterministic
    dynamics R equals the true state reward up to a constant. Returns (R (S,), f (S,), residual rms).
    """
    S, A = r_bar_sa.shape
    X = np.hstack([np.repeat(np.eye(S), A, axis=0), shaping_design(P, gamma)])
    sol, *_ = np.linalg.lstsq(X, r_bar_sa.reshape(-1), rcond=None)
    R, f = sol[:S], sol[S:]
    resid = r_bar_sa.reshape(-1) - X @ sol
    return R, f, float(np.sqrt(np.mean(resid**2)))
