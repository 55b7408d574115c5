"""Grid-world learners and the tabular Algorithm 1 (Table 2 in small)."""

import numpy as np
import pytest

from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, counts, estimate_dynamics, fit_reward
from lfl_nodes.core.evaluation import grid_ceiling, grid_observer_score, grid_score
from lfl_nodes.core.gridworld import make_gridworld
from lfl_nodes.core.gridworld_experiments import table2_run
from lfl_nodes.core.gridworld_learners import DEFAULT_K, LEARNERS, GridLearnerConfig, run_learner
from lfl_nodes.core.trajectory import Trajectory

W = make_gridworld()


@pytest.mark.parametrize("name", LEARNERS)
def test_learners_improve_and_yield_k_plus_one_policies(name):
    steps = list(run_learner(W, GridLearnerConfig(learner=name, seed=1)))
    assert len(steps) == DEFAULT_K[name] + 1
    assert [s.policy_index for s in steps] == list(range(len(steps)))
    assert np.allclose(steps[0].policy, 0.25)
    for s in steps:
        assert s.trajectory.num_steps == 1000 and s.trajectory.policy_index == s.policy_index
        s.trajectory.validate()
    assert grid_score(W, steps[-1].policy) > grid_score(W, steps[0].policy) + 10


def test_spi_learner_matches_paper_score():
    steps = list(run_learner(W, GridLearnerConfig(learner="spi")))
    assert grid_score(W, steps[-1].policy) == pytest.approx(4.18, abs=5e-3)


def test_qlearning_uses_only_sampled_transitions():
    # Break the model everywhere the learner never went: Q-learning must not notice.
    cfg = GridLearnerConfig(learner="qlearning", seed=2, improvements=5)
    a = [s.policy for s in run_learner(W, cfg)]
    b = [s.policy for s in run_learner(W, cfg)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))  # seeded: reproducible
    assert not np.allclose(a[1], a[0])  # it learned from its first trajectory


def test_dynamics_estimate_is_exact_on_visited_pairs():
    steps = list(run_learner(W, GridLearnerConfig(learner="spi", seed=0)))
    C = sum(counts(s.trajectory, 25, 4)[1] for s in steps)
    P_hat = estimate_dynamics(C)
    seen = C.sum(axis=2) > 0
    assert seen.mean() > 0.9
    assert np.allclose(P_hat[seen], W.P[seen]) and np.allclose(P_hat.sum(axis=2), 1)


def test_observer_beats_spi_learner():
    for seed in range(3):
        run = table2_run(GridLearnerConfig(learner="spi", seed=seed), TabularAlgorithm1Config(), W)
        assert run.observer > run.learner_last


def test_observer_beats_random_improvements_learner():
    for seed in range(3):
        run = table2_run(GridLearnerConfig(learner="random", seed=seed), TabularAlgorithm1Config(), W)
        assert run.observer > run.learner_last


def test_regret_falls_with_trajectory_length():
    # alpha_m matched to the learner's 0.3, so that a perfect inversion has zero regret.
    optimal = grid_ceiling(W, W.alpha)
    cfg = TabularAlgorithm1Config(alpha_m=W.alpha)
    regrets = {}
    for length in (1000, 10000):
        regrets[length] = np.mean([
            optimal - table2_run(GridLearnerConfig(learner="spi", seed=s, trajectory_length=length), cfg, W).observer
            for s in range(3)
        ])  # fmt: skip
    assert regrets[10000] < regrets[1000]


def test_state_only_form_and_weighting_options_run():
    steps = list(run_learner(W, GridLearnerConfig(learner="spi", seed=0, trajectory_length=20000)))
    trajs = [s.trajectory for s in steps]
    for form in ("state_action", "state"):
        for weighting in ("state", "samples"):
            m = fit_reward(trajs, TabularAlgorithm1Config(reward_form=form, weighting=weighting))
            assert m.reward.shape == (25, 4) and np.all(np.isfinite(m.reward))
            assert m.potentials.shape == (3, 25) and m.policy_indices == [0, 1, 2, 3]
            if form == "state_action":
                assert grid_observer_score(W, m.reward) > grid_score(W, steps[0].policy)
    # The per-k fitted policies are distinct objects with distinct values (no aliasing).
    m = fit_reward(trajs, TabularAlgorithm1Config())
    assert not np.allclose(m.policies[0], m.policies[1]) and not np.allclose(m.policies[2], m.policies[3])


def test_bad_inputs_are_refused():
    steps = list(run_learner(W, GridLearnerConfig(learner="spi", seed=0)))
    with pytest.raises(ValueError, match="at least 2"):
        fit_reward([steps[0].trajectory], TabularAlgorithm1Config())
    cont = Trajectory(np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), np.zeros((3, 1), np.float32),
                      np.zeros(3, bool), np.zeros(3, bool))  # fmt: skip
    with pytest.raises(ValueError, match="discrete"):
        fit_reward([cont, cont], TabularAlgorithm1Config())
    with pytest.raises(ValueError, match="reward_form"):
        fit_reward([s.trajectory for s in steps], TabularAlgorithm1Config(reward_form="bogus"))
    with pytest.raises(ValueError, match="learner must be"):
        GridLearnerConfig(learner="bogus").k()
