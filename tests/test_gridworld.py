"""Grid world, soft MDP tools and exact inversion: Table 1 pinned; shaping invariance as a property."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfl_nodes.bench.gridworld_experiments import table1
from lfl_nodes.core.gridworld import cell, make_gridworld, sample_trajectory
from lfl_nodes.core.inversion import r_bar, shaping_design, state_only_reward
from lfl_nodes.core.soft_mdp import (
    soft_policy_evaluation,
    soft_policy_improvement,
    soft_value_iteration,
    softmax_policy,
)

W = make_gridworld()


def test_dynamics_and_reward():
    assert W.P.shape == (25, 4, 25) and np.allclose(W.P.sum(axis=2), 1)
    nxt = W.next_state
    down, up, left, right = range(4)
    assert nxt[cell(0, 0), up] == cell(0, 0) and nxt[cell(0, 0), left] == cell(0, 0)
    assert nxt[cell(0, 0), down] == cell(1, 0) and nxt[cell(0, 0), right] == cell(0, 1)
    assert nxt[cell(4, 3), right] == cell(4, 4) and nxt[cell(3, 4), right] == cell(3, 4)
    for reset in (cell(4, 4), cell(2, 2)):
        assert np.all(nxt[reset] == cell(0, 0))
    assert W.r[cell(4, 4), 0] == 10 and W.r[cell(0, 4), 2] == -12 and W.r[cell(4, 0), 1] == 0
    assert W.r[cell(2, 2), 0] == -1 and W.r[cell(1, 3), 3] == -1


def test_table1_pinned():
    t = table1()
    assert t["optimal"] == pytest.approx(5.684, abs=1e-3)
    assert t["learner_pi1"] == pytest.approx(-19.795, abs=1e-3)
    assert t["learner_pi2"] == pytest.approx(0.727, abs=1e-3)
    assert t["optimal"] - t["observer_r_bar"] < 1e-6
    assert t["optimal"] - t["observer_state_only"] < 1e-6
    assert t["state_only_max_deviation"] < 1e-6


def test_soft_evaluation_is_a_fixed_point():
    rng = np.random.default_rng(0)
    pi = rng.dirichlet(np.ones(4), size=25)
    v, Q = soft_policy_evaluation(W.P, W.r, pi, W.alpha, W.gamma)
    v_again = np.sum(pi * (Q - W.alpha * np.log(pi)), axis=1)
    assert np.allclose(v, v_again, atol=1e-10)


def test_soft_value_iteration_is_stable_and_optimal():
    Q, pi = soft_value_iteration(W.P, 1000 * W.r, W.alpha, W.gamma, tol=1e-6)  # huge Q/alpha: no overflow
    assert np.all(np.isfinite(Q)) and np.allclose(pi.sum(axis=1), 1)
    Q, pi = soft_value_iteration(W.P, W.r, W.alpha, W.gamma)
    # The soft-optimal policy is its own soft improvement.
    assert np.allclose(soft_policy_improvement(W.P, W.r, pi, W.alpha, W.gamma), pi, atol=1e-9)


def test_sampled_trajectory_follows_dynamics():
    rng = np.random.default_rng(3)
    t = sample_trajectory(W.P, np.full((25, 4), 0.25), 500, rng)
    s, a, s2 = (x[:, 0].astype(int) for x in (t.observations, t.actions, t.next_observations))
    assert s[0] == 0 and np.all(W.next_state[s, a] == s2) and np.all(s[1:] == s2[:-1])
    t.validate()


def random_mdp(seed, S, A, deterministic=False):
    rng = np.random.default_rng(seed)
    if deterministic:
        P = np.zeros((S, A, S))
        P[np.arange(S)[:, None], np.arange(A)[None, :], rng.integers(0, S, (S, A))] = 1.0
    else:
        P = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    return rng, P, rng.normal(0, 1, (S, A))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    S=st.integers(2, 10),
    A=st.integers(2, 5),
    alpha=st.floats(0.1, 2.0),
    gamma=st.floats(0.5, 0.95),
)
def test_inverting_spi_keeps_the_optimal_policy(seed, S, A, alpha, gamma):
    rng, P, r = random_mdp(seed, S, A)
    pi_1 = rng.dirichlet(np.ones(A), size=S)
    pi_2 = soft_policy_improvement(P, r, pi_1, alpha, gamma)
    rb = r_bar(P, pi_1, pi_2, alpha, gamma)
    _, pi_true = soft_value_iteration(P, r, alpha, gamma)
    _, pi_rec = soft_value_iteration(P, rb, alpha, gamma)
    assert np.max(np.abs(pi_true - pi_rec)) < 1e-6
    # r_bar - r is a shaping: f(s) - gamma E f(s') for some f (least-squares residual ~ 0).
    G = shaping_design(P, gamma)
    f, *_ = np.linalg.lstsq(G, (rb - r).reshape(-1), rcond=None)
    assert np.max(np.abs(G @ f - (rb - r).reshape(-1))) < 1e-6


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), S=st.integers(3, 10), A=st.integers(2, 4))
def test_shaped_reward_has_the_same_spi(seed, S, A):
    rng, P, r = random_mdp(seed, S, A)
    f = rng.normal(0, 3, S)
    shaped = r + shaping_design(P, 0.9).dot(f).reshape(S, A)
    pi = rng.dirichlet(np.ones(A), size=S)
    assert np.allclose(soft_policy_improvement(P, r, pi, 0.5, 0.9), soft_policy_improvement(P, shaped, pi, 0.5, 0.9))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), S=st.integers(3, 9))
def test_state_only_reward_recovers_r_on_deterministic_mdps(seed, S):
    A = 3
    rng, P, _ = random_mdp(seed, S, A, deterministic=True)
    R_true = rng.normal(0, 1, S)
    r = np.repeat(R_true[:, None], A, axis=1)
    pi_1 = softmax_policy(rng.normal(0, 1, (S, A)), 1.0)
    pi_2 = soft_policy_improvement(P, r, pi_1, 0.5, 0.9)
    R, _, resid = state_only_reward(r_bar(P, pi_1, pi_2, 0.5, 0.9), P, 0.9)
    assert resid < 1e-8
    # Identified up to a constant wherever the transition graph ties the states together, so
    # compare the observer's behaviour rather than the raw numbers on arbitrary graphs.
    _, pi_true = soft_value_iteration(P, r, 0.5, 0.9)
    _, pi_rec = soft_value_iteration(P, np.repeat(R[:, None], A, axis=1), 0.5, 0.9)
    assert np.max(np.abs(pi_true - pi_rec)) < 1e-6


def test_the_gridworld_bench_leaves_one_metrics_row_per_table2_run(tmp_path):
    """bench_gridworld at 1 seed: gridworld_runs.csv holds every Table 2 run, as its JSON does."""
    import csv
    import json

    from lfl_nodes.bench import gridworld as bench

    assert bench.main(["--seeds", "1", "--results-dir", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "gridworld_runs.csv").open()))
    runs = json.loads((tmp_path / "gridworld.json").read_text())["runs"]
    assert [r["learner"] for r in rows] == [r["learner"] for r in runs] and len(rows) == 4
    assert [float(r["observer"]) for r in rows] == pytest.approx([r["observer"] for r in runs], rel=1e-5)
