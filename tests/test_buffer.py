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


def test_on_accept_runs_for_an_accepted_chunk_only_and_before_anything_changes():
    """The observer stores a chunk in ``on_accept``: a refused chunk is never stored, and one whose
    storing fails is not taken (the buffer and its counters are as before)."""
    buf, seen = TrajectoryBuffer(), []
    buf.add("r", 0, True, traj(policy=0), on_accept=lambda: seen.append(buf.accepted_chunks))
    assert seen == [0] and buf.accepted_chunks == 1  # called before the count moved
    with pytest.raises(ChunkRejected):
        buf.add("r", 0, True, traj(policy=0), on_accept=lambda: seen.append("stored a duplicate"))
    assert seen == [0]

    def disk_full():
        raise OSError("No space left on device")

    with pytest.raises(ChunkRejected, match="store_failed: .*No space left"):  # counted, not raised through
        buf.add("r", 0, True, traj(policy=1), on_accept=disk_full)
    assert buf.complete_policies() == [0] and buf.accepted_chunks == 1 and buf.run_id == "r"
    assert buf.rejected["store_failed"] == 1
    buf.add("r", 0, True, traj(policy=1))  # the same chunk again, once it can be stored
    assert buf.complete_policies() == [0, 1]


def test_a_chunk_with_other_statistics_than_its_policy_is_refused():
    """One policy's chunks are cut from one trajectory: a chunk whose normalisation differs from
    its first chunk's would be dropped silently when the pieces are joined, so it is refused."""
    t = traj(10, policy=3)
    t.obs_mean, t.obs_var, t.obs_count = np.zeros(3), np.ones(3), 5.0
    parts = t.split(4)
    buf = TrajectoryBuffer()
    buf.add("r", 0, False, parts[0])
    parts[1].obs_var = np.full(3, 2.0)
    with pytest.raises(ChunkRejected, match="inconsistent_norm"):
        buf.add("r", 1, False, parts[1])
    assert buf.rejected["inconsistent_norm"] == 1 and buf.accepted_chunks == 1
    parts[1].obs_var = np.ones(3)
    buf.add("r", 1, False, parts[1])
    assert buf.add("r", 2, True, parts[2]).obs_count == 5.0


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


def grid(t=2, states=25, actions=4):
    """A discrete chunk of ``t`` steps (state and action 0) of a ``states`` x ``actions`` world."""
    piece = traj(t=t, d=1, a=1)
    piece.num_states, piece.num_actions = states, actions
    piece.observations[:] = piece.next_observations[:] = piece.actions[:] = 0
    return piece


def test_absurd_sizes_are_refused_before_they_fix_the_runs_dims():
    from lfl_nodes.core.trajectory import TrajectoryError

    empty = Trajectory(np.zeros((0, 2**32 - 1), np.float32), np.zeros((0, 2**32 - 1), np.float32),
                       np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, bool))  # fmt: skip
    with pytest.raises(TrajectoryError, match="num_steps"):
        empty.validate()
    buf = TrajectoryBuffer()  # an observer without env dims (bag_observer, an env that does not build here)
    for piece, field in ((traj(t=1, d=65_537), "obs_dim"), (traj(t=1, a=65_537), "act_dim"),
                         (grid(states=20_000_000), "num_states"), (grid(states=20_000), "num_states"),
                         (grid(actions=65), "num_actions")):  # fmt: skip
        with pytest.raises(ChunkRejected, match=f"{field}: .* over this observer's max_") as e:
            buf.add("r", 0, True, piece)
        assert e.value.reason == "too_large"
    assert buf.rejected == {"too_large": 5} and buf.dims is None and buf.run_id == "" and not buf.complete
    feed(buf, "r", grid(t=8))  # the grid world's 25 x 4 is well inside the defaults
    assert buf.dims == (1, 1, 25, 4) and buf.complete_policies() == [0]


def test_a_stream_that_never_ends_its_trajectories_is_bounded():
    """Each chunk may be small and still a publisher could grow one trajectory, or open ever more,
    without end: past max_trajectory_steps or max_open_trajectories chunks are too_large."""
    from lfl_nodes.core.trajectory import ChunkLimits

    buf = TrajectoryBuffer(limits=ChunkLimits(max_trajectory_steps=25, max_open_trajectories=2))
    for i, piece in enumerate(traj(t=30, policy=0).split(10)):
        if i < 2:
            buf.add("r", i, False, piece)
        else:
            with pytest.raises(ChunkRejected, match="30 steps, over max_trajectory_steps 25"):
                buf.add("r", i, True, piece)
    buf.add("r", 0, False, traj(t=5, policy=1))
    with pytest.raises(ChunkRejected, match="2 trajectories in progress"):
        buf.add("r", 0, False, traj(t=5, policy=2))
    assert buf.rejected == {"too_large": 2} and buf.partial_policies() == [0, 1]
    assert buf.add("r", 0, True, traj(t=5, policy=3)).num_steps == 5  # a whole one in one chunk opens nothing


def test_the_size_limits_are_the_observers_parameters():
    """num_states 20000 (whose tabular fit would hold 12 GiB) passes only where max_states says so;
    chunks over max_steps or max_chunk_bytes are refused, counted as too_large, and bind nothing."""
    from lfl_nodes.core.trajectory import ChunkLimits

    with pytest.raises(ValueError, match="max_states must be >= 1"):
        ChunkLimits(max_states=0)
    limits = ChunkLimits(max_steps=100, max_chunk_bytes=10_000)
    buf = TrajectoryBuffer(limits=limits)
    with pytest.raises(ChunkRejected, match="num_steps: 101 is over this observer's max_steps 100") as e:
        buf.add("r", 0, True, traj(t=101, d=1, a=1))  # 101 x (2 + 1) x 4 + 2 x 101 = 1,414 bytes: steps alone
    assert e.value.reason == "too_large"
    big = traj(t=100, d=12, a=2)  # 100 x (12 + 12 + 2) x 4 + 200 = 10,600 bytes
    assert big.nbytes == 10_600
    with pytest.raises(ChunkRejected, match="chunk_bytes: 10600 is over this observer's max_chunk_bytes 10000"):
        buf.add("r", 0, True, big)
    assert buf.rejected == {"too_large": 2} and buf.dims is None
    feed(buf, "r", traj(t=100, d=11, a=2))  # 100 x 24 x 4 + 200 = 9,800 bytes: taken
    assert buf.complete_policies() == [0]
    roomy = TrajectoryBuffer(limits=ChunkLimits(max_states=20_000))
    roomy.add("r", 0, True, grid(states=20_000))
    assert roomy.dims == (1, 1, 20_000, 4)


def test_a_tabular_fit_too_large_for_its_memory_limit_is_refused_before_it_allocates():
    import tracemalloc

    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, fit_bytes, fit_reward

    pieces = [grid(t=50, states=20_000) for _ in range(2)]
    for k, p in enumerate(pieces):
        p.policy_index = k
    assert fit_bytes(20_000, 4, 1) > 12 * 2**30  # (S, A, S) alone: 11.9 GiB
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"20000 states x 4 actions .* needs about \d+ MiB, over max_fit_mib 1024"):
            fit_reward(pieces, TabularAlgorithm1Config())
        assert tracemalloc.get_traced_memory()[1] < 2**20  # nothing sized from S was allocated
    finally:
        tracemalloc.stop()
    assert fit_bytes(25, 4, 50) < 2**30  # the grid world, 51 policies (qlearning's K): well inside


def test_a_chunk_of_another_env_is_refused_when_the_envs_dims_are_known():
    buf = TrajectoryBuffer(dims=(1, 1, 25, 4))  # a grid-world observer
    with pytest.raises(ChunkRejected) as e:
        buf.add("r", 0, True, traj(d=17, a=6))
    assert e.value.reason == "inconsistent_dims" and buf.run_id == ""
