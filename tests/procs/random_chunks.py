"""Deterministic random trajectories with random sizes, shared by the publisher process and
the test that checks what the subscriber received."""

import numpy as np

from lfl_nodes.core.trajectory import Trajectory


def random_trajectory(rng: np.random.Generator, policy_index: int) -> Trajectory:
    t = int(rng.integers(0, 3000))
    d = int(rng.integers(1, 40))
    a = int(rng.integers(1, 10))
    with_stats = bool(rng.integers(0, 2))
    return Trajectory(
        observations=rng.standard_normal((t, d)).astype(np.float32),
        next_observations=rng.standard_normal((t, d)).astype(np.float32),
        actions=rng.uniform(-1, 1, (t, a)).astype(np.float32),
        terminated=rng.integers(0, 2, t).astype(bool),
        truncated=rng.integers(0, 2, t).astype(bool),
        policy_index=policy_index,
        env_index=int(rng.integers(0, 32)),
        obs_mean=rng.standard_normal(d if with_stats else 0),
        obs_var=rng.uniform(0.1, 2, d if with_stats else 0),
        obs_count=float(rng.integers(0, 10**6)),
    )


def random_trajectories(seed: int, count: int) -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    return [random_trajectory(rng, i) for i in range(count)]
