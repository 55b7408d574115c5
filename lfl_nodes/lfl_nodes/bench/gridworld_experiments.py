"""The paper's grid-world experiments as functions: Table 1 (exact inversion) and one run of
Table 2 (Algorithm 1 from trajectories). Used by scripts/bench_gridworld and the tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, fit_reward
from lfl_nodes.core.evaluation import grid_observer_score, grid_score
from lfl_nodes.core.gridworld import GridWorld, make_gridworld, sample_trajectory
from lfl_nodes.core.gridworld_learners import GridLearnerConfig, run_learner
from lfl_nodes.core.inversion import r_bar, state_only_reward
from lfl_nodes.core.soft_mdp import soft_policy_improvement, soft_value_iteration

PAPER_TABLE1 = {"optimal": 5.68, "learner_pi1": -19.7, "learner_pi2": 0.72, "observer_r_bar": 5.68,
                "observer_state_only": 5.68}  # fmt: skip
PAPER_TABLE2 = {
    "spi": {"k": 3, "learner": "4.18", "observer": "4.68 +- 0.24"},
    "svi": {"k": 20, "learner": "3.59", "observer": "4.73 +- 0.61"},
    "qlearning": {"k": 50, "learner": "3.99 +- 0.88", "observer": "3.65 +- 0.78"},
    "random": {"k": 10, "learner": "1.76 +- 2.64", "observer": "3.95 +- 0.49"},
}


def table1(world: GridWorld | None = None) -> dict:
    """Exact policies: pi_1 uniform, pi_2 = SPI(pi_1); invert with Theorem 2 and sec. 4.3."""
    w = world or make_gridworld()
    S, A = w.num_states, w.num_actions
    pi_1 = np.full((S, A), 1.0 / A)
    pi_2 = soft_policy_improvement(w.P, w.r, pi_1, w.alpha, w.gamma)
    _, pi_star = soft_value_iteration(w.P, w.r, w.alpha, w.gamma)
    rb = r_bar(w.P, pi_1, pi_2, w.alpha, w.gamma)
    R, _, _ = state_only_reward(rb, w.P, w.gamma)
    true_R = w.r[:, 0]
    return {
        "optimal": grid_score(w, pi_star),
        "learner_pi1": grid_score(w, pi_1),
        "learner_pi2": grid_score(w, pi_2),
        "observer_r_bar": grid_observer_score(w, rb),
        "observer_state_only": grid_observer_score(w, np.repeat(R[:, None], A, axis=1)),
        "state_only_max_deviation": float(np.max(np.abs((R - R.mean()) - (true_R - true_R.mean())))),
    }


@dataclass
class Table2Run:
    learner: str
    seed: int
    k: int
    learner_first: float
    learner_last: float
    learner_improving: bool  # every observed policy scores at least its predecessor
    learner_improving_after_first: bool  # the same from the second policy on
    learner_worst_drop: float  # largest fall in score from one observed policy to the next (0 if none)
    observer: float
    fit_loss: float


def table2_run(learner: GridLearnerConfig, observer: TabularAlgorithm1Config, world: GridWorld | None = None,
               observer_length: int = 0):  # fmt: skip
    """One seed of Table 2: run the learner, invert its trajectories, score the observer.
    observer_length > 0: the observer sees instead fresh trajectories of that length, one per learner
    policy (the learner still learns from its own), which tells estimation error from the model's."""
    w = world or make_gridworld()
    steps = list(run_learner(w, learner))
    trajs = [s.trajectory for s in steps]
    if observer_length:
        rng = np.random.default_rng([learner.seed, observer_length])
        trajs = [sample_trajectory(w.P, s.policy, observer_length, rng, w.start, policy_index=s.policy_index)
                 for s in steps]  # fmt: skip
    model = fit_reward(trajs, observer)
    scores = [grid_score(w, s.policy) for s in steps]
    return Table2Run(
        learner=learner.learner,
        seed=learner.seed,
        k=len(steps) - 1,
        learner_first=scores[0],
        learner_last=scores[-1],
        learner_improving=bool(np.all(np.diff(scores) >= -1e-9)),
        learner_improving_after_first=bool(np.all(np.diff(scores[1:]) >= -1e-9)),
        learner_worst_drop=float(max(0.0, -np.min(np.diff(scores), initial=0.0))),
        observer=grid_observer_score(w, model.reward),
        fit_loss=model.loss,
    )
