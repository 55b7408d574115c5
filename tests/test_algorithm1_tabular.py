"""Grid-world learners and the tabular Algorithm 1 (Table 2 in small)."""

import dataclasses

import numpy as np
import pytest

from lfl_nodes.bench.gridworld_experiments import table2_run
from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, counts, estimate_dynamics, fit_reward
from lfl_nodes.core.evaluation import grid_ceiling, grid_observer_score, grid_score
from lfl_nodes.core.gridworld import make_gridworld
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


@pytest.mark.parametrize("cfg", [
    GridLearnerConfig(learner="qlearning", seed=2, improvements=5, trajectory_length=40),
    GridLearnerConfig(learner="svi", seed=2, improvements=5, trajectory_length=40),
])  # fmt: skip
def test_learner_uses_only_its_own_experience(cfg):
    # Change the world everywhere the learner never went: a learner that learns only from its own
    # transitions cannot notice, so it produces the very same policies.
    a = [s for s in run_learner(W, cfg)]
    tried = sum(counts(s.trajectory, 25, 4)[0] for s in a) > 0
    assert 0.1 < tried.mean() < 0.9
    P2, r2 = W.P.copy(), W.r.copy()
    P2[~tried] = np.eye(25)[24]  # untried pairs lead to the +10 cell
    r2[~tried] = 50.0
    b = [s.policy for s in run_learner(dataclasses.replace(W, P=P2, r=r2), cfg)]
    assert all(np.array_equal(x.policy, y) for x, y in zip(a, b, strict=True))
    assert not np.allclose(a[1].policy, a[0].policy)  # it learned from its first trajectory


def test_svi_learner_sees_the_true_model_only_when_told():
    cfg = GridLearnerConfig(learner="svi", seed=2, improvements=5, trajectory_length=40)
    own = [s.policy for s in run_learner(W, cfg)]
    true = [s.policy for s in run_learner(W, dataclasses.replace(cfg, svi_model="true"))]
    assert not np.allclose(own[-1], true[-1])
    with pytest.raises(ValueError, match="svi_model"):
        list(run_learner(W, dataclasses.replace(cfg, svi_model="oracle")))


def test_svi_learner_improves_and_matches_paper_score():
    # The step 0.25 is calibrated on the paper's SVI learner (3.59 at K = 20); plain SVI (step 1) is
    # not monotone: its score falls from 3.7 to 0.9 between backups 6 and 12.
    for seed in range(3):
        scores = [grid_score(W, s.policy) for s in run_learner(W, GridLearnerConfig(learner="svi", seed=seed))]
        assert np.all(np.diff(scores[1:]) >= -1e-9)  # every step after the first improves
        assert scores[-1] == pytest.approx(3.5, abs=0.1)
    plain = [grid_score(W, s.policy)
             for s in run_learner(W, GridLearnerConfig(learner="svi", svi_step=1.0, svi_model="true"))]  # fmt: skip
    assert np.min(np.diff(plain)) < -1.0 and plain[-1] == pytest.approx(5.382, abs=1e-3)


def test_observer_beats_svi_learner():
    for seed in range(3):
        run = table2_run(GridLearnerConfig(learner="svi", seed=seed), TabularAlgorithm1Config(), W)
        assert run.observer > run.learner_last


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
