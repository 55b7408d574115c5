"""The observer's buffer: complete trajectories assembled; bad chunks counted and dropped."""

import numpy as np
import pytest

from lfl_nodes.core.buffer import ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.trajectory import Trajectory


def traj(t=10, policy=0, env=0, d=3, a=2, seed=0):
    rng = np.random.default_rng(seed)
    return Trajectory(
        rng.standard_normal((t, d)).astype(np.float32), rng.standard_normal((t, d)).astype(np.float32),
        rng.standard_normal((t, a)).astype(np.float32), np.zeros(t, bool), np.zeros(t, bool),
        policy_index=policy, env_index=env,
    )  # fmt: skip


def feed(buf, run, t: Trajectory, size=4):
    out = None
    parts = t.split(size)
    for i, p in enumerate(parts):
        out = buf.add(run, i, i == len(parts) - 1, p)
    return out


def test_assembles_chunks_in_order():
    buf = TrajectoryBuffer()
    t = traj(10)
    whole = feed(buf, "r", t)
    assert np.array_equal(whole.observations, t.observations)
    assert buf.complete_policies() == [0] and buf.accepted_chunks == 3 and buf.run_id == "r"


@pytest.mark.parametrize(
    "bad, reason",
    [
        (lambda b: b.add("other", 0, True, traj(policy=5)), "foreign_run"),
        (lambda b: b.add("r", 0, True, traj(policy=0)), "duplicate"),
        (lambda b: b.add("r", 2, True, traj(policy=6)), "out_of_order"),
        (lambda b: b.add("r", 0, True, traj(policy=7, d=4)), "inconsistent_dims"),
    ],
)
def test_rejects_are_counted_and_change_nothing(bad, reason):
    buf = TrajectoryBuffer()
    feed(buf, "r", traj(policy=0))
    before = (buf.complete_policies(), buf.partial_policies(), buf.buffered_steps(), buf.accepted_chunks)
    with pytest.raises(ChunkRejected) as e:
        bad(buf)
    assert e.value.reason == reason
    assert buf.rejected[reason] == 1
    assert (
        buf.complete_policies(),
        buf.partial_policies(),
        buf.buffered_steps(),
        buf.accepted_chunks,
    ) == before
    feed(buf, "r", traj(policy=1))  # keeps serving
    assert buf.complete_policies() == [0, 1]


def test_duplicate_chunk_mid_trajectory():
    buf = TrajectoryBuffer()
    parts = traj(10, policy=2).split(4)
    buf.add("r", 0, False, parts[0])
    with pytest.raises(ChunkRejected, match="duplicate"):
        buf.add("r", 0, False, parts[0])
    buf.add("r", 1, False, parts[1])
    assert buf.add("r", 2, True, parts[2]).num_steps == 10


def test_window_and_env_filter():
    buf = TrajectoryBuffer(env_index=1)
    for k in range(5):
        feed(buf, "r", traj(policy=k, env=1, seed=k))
    with pytest.raises(ChunkRejected, match="wrong_env"):
        buf.add("r", 0, True, traj(policy=9, env=0))
    assert [t.policy_index for t in buf.trajectories(window=3)] == [2, 3, 4]


def test_a_window_bounds_what_the_buffer_keeps_in_memory():
    buf = TrajectoryBuffer(keep=2)
    for k in range(6):
        for env in (0, 1):
            feed(buf, "r", traj(t=100, policy=k, env=env, seed=k))
    assert sorted(buf.complete) == [(4, 0), (4, 1), (5, 0), (5, 1)]  # the last 2 policies, both envs
    assert buf.buffered_steps() == 400 and buf.complete_policies() == [0, 1, 2, 3, 4, 5]
    assert [t.policy_index for t in buf.trajectories()] == [4, 5] and buf.trajectories()[0].num_steps == 200
    with pytest.raises(ChunkRejected, match="duplicate"):  # let go of, still complete
        buf.add("r", 0, True, traj(policy=1, env=0))
    unbounded = TrajectoryBuffer()
    for k in range(6):
        feed(unbounded, "r", traj(t=100, policy=k, seed=k))
    assert unbounded.buffered_steps() == 600


@pytest.mark.parametrize("run_id", ["../../x", "..", ".", "", "r\u00e9sum\u00e9", "x" * 300, "a/b"])
def test_a_run_id_that_is_no_directory_name_binds_nothing(run_id):
    buf = TrajectoryBuffer()
    with pytest.raises(ChunkRejected) as e:
        buf.add(run_id, 0, True, traj())
    assert e.value.reason == "malformed" and "run id" in str(e.value)
    assert buf.run_id == "" and buf.dims is None and buf.rejected["malformed"] == 1
    feed(buf, "r-1.a_b", traj())  # the next valid run is followed
    assert buf.run_id == "r-1.a_b" and buf.complete_policies() == [0]


def test_absurd_sizes_are_refused_before_they_fix_the_runs_dims():
    from lfl_nodes.core.trajectory import MAX_DIM, TrajectoryError

    empty = Trajectory(np.zeros((0, 2**32 - 1), np.float32), np.zeros((0, 2**32 - 1), np.float32),
                       np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, bool))  # fmt: skip
    with pytest.raises(TrajectoryError, match="num_steps"):
        empty.validate()
    with pytest.raises(TrajectoryError, match="obs_dim"):
        traj(t=1, d=MAX_DIM + 1).validate()
    grid = traj(t=2, d=1, a=1)
    grid.num_states, grid.num_actions = 20_000_000, 4
    grid.observations[:] = grid.next_observations[:] = grid.actions[:] = 0
    with pytest.raises(TrajectoryError, match="num_states"):
        grid.validate()


def test_a_chunk_of_another_env_is_refused_when_the_envs_dims_are_known():
    buf = TrajectoryBuffer(dims=(1, 1, 25, 4))  # a grid-world observer
    with pytest.raises(ChunkRejected) as e:
        buf.add("r", 0, True, traj(d=17, a=6))
    assert e.value.reason == "inconsistent_dims" and buf.run_id == ""
