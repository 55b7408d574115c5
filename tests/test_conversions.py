"""numpy <-> TrajectoryChunk: every field round-trips bit-identically; bad messages name the field."""

import sys
from pathlib import Path

import numpy as np
import pytest

from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.core.trajectory import Trajectory, TrajectoryError
from lfl_nodes.nodes.conversions import chunk_to_trajectory, trajectory_to_chunks

sys.path.insert(0, str(Path(__file__).parent / "procs"))
from random_chunks import random_trajectory  # noqa: E402

FIELDS = ("observations", "next_observations", "actions", "terminated", "truncated", "obs_mean", "obs_var")


def assert_same(a: Trajectory, b: Trajectory):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        assert np.asarray(x).tobytes() == np.asarray(y, dtype=np.asarray(x).dtype).tobytes(), f
    for f in ("policy_index", "env_index", "num_states", "num_actions", "obs_count"):
        assert getattr(a, f) == getattr(b, f), f


def make(t, d=17, a=6, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return Trajectory(
        rng.standard_normal((t, d)).astype(np.float32),
        rng.standard_normal((t, d)).astype(np.float32),
        rng.standard_normal((t, a)).astype(np.float32),
        rng.integers(0, 2, t).astype(bool),
        rng.integers(0, 2, t).astype(bool),
        **kw,
    )


@pytest.mark.parametrize("seed", range(20))
def test_round_trip_random(seed):
    traj = random_trajectory(np.random.default_rng(seed), policy_index=seed)
    (msg,) = trajectory_to_chunks(traj, "run", max_steps=10**6)
    back = chunk_to_trajectory(msg)
    assert_same(traj, back)
    assert msg.run_id == "run" and msg.chunk_index == 0 and msg.last_chunk


def test_round_trip_empty():
    traj = make(0, policy_index=3)
    msgs = trajectory_to_chunks(traj, "run")
    assert len(msgs) == 1 and msgs[0].num_steps == 0 and msgs[0].last_chunk
    with pytest.raises(TrajectoryError, match="num_steps"):  # an empty chunk cannot fix a run's dims
        chunk_to_trajectory(msgs[0])


def test_round_trip_large_and_chunked():
    # A whole 32-env PPO batch worth of HalfCheetah steps on one env: 65,536 x 17.
    traj = make(65536, obs_mean=np.arange(17.0), obs_var=np.ones(17), obs_count=1e6)
    msgs = trajectory_to_chunks(traj, "run", max_steps=2048)
    assert len(msgs) == 32
    assert [m.chunk_index for m in msgs] == list(range(32))
    assert [m.last_chunk for m in msgs] == [False] * 31 + [True]
    back = Trajectory.concatenate([chunk_to_trajectory(m) for m in msgs])
    assert_same(traj, back)


def test_extreme_values_survive():
    traj = make(4, d=3, a=2)
    traj.observations[:] = np.array([np.finfo(np.float32).max, np.finfo(np.float32).tiny, -0.0], dtype=np.float32)
    assert_same(traj, chunk_to_trajectory(trajectory_to_chunks(traj, "r")[0]))


def test_discrete_round_trip():
    rng = np.random.default_rng(1)
    s = rng.integers(0, 25, (1000, 1)).astype(np.float32)
    a = rng.integers(0, 4, (1000, 1)).astype(np.float32)
    traj = Trajectory(s, np.roll(s, -1, 0), a, np.zeros(1000, bool), np.zeros(1000, bool), num_states=25, num_actions=4)
    assert_same(traj, chunk_to_trajectory(trajectory_to_chunks(traj, "r")[0]))


def test_conversion_is_not_elementwise():
    # A 2048 x 17 array must not go through a Python list: the field is filled from bytes.
    import array

    msg = trajectory_to_chunks(make(2048), "r")[0]
    assert isinstance(msg.observations, array.array) and msg.observations.typecode == "f"
    view = chunk_to_trajectory(msg).observations
    assert not view.flags.owndata  # zero-copy view into the message buffer


def _good_msg() -> TrajectoryChunk:
    return trajectory_to_chunks(make(10, d=3, a=2), "run")[0]


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda m: setattr(m, "num_steps", 11), "observations"),
        (lambda m: setattr(m, "obs_dim", 4), "observations"),
        (lambda m: setattr(m, "act_dim", 3), "actions"),
        (lambda m: setattr(m, "obs_dim", 0), "obs_dim"),
        (lambda m: setattr(m, "act_dim", 0), "act_dim"),
        (lambda m: setattr(m, "run_id", ""), "run_id"),
        (lambda m: m.observations.__setitem__(4, float("nan")), "observations"),
        (lambda m: m.next_observations.__setitem__(0, float("inf")), "next_observations"),
        (lambda m: m.actions.__setitem__(1, float("nan")), "actions"),
        (lambda m: setattr(m, "terminated", bytes(9)), "terminated"),
        (lambda m: setattr(m, "truncated", bytes([2] * 10)), "truncated"),
        (lambda m: setattr(m, "obs_mean", [0.0, 1.0]), "obs_mean"),
        (lambda m: setattr(m, "obs_count", float("nan")), "obs_count"),
        (lambda m: (setattr(m, "obs_mean", [0.0] * 3), setattr(m, "obs_var", [1.0, -1.0, 1.0])), "obs_var"),
        (lambda m: setattr(m, "num_actions", 2), "actions"),
    ],
)
def test_inconsistent_message_names_the_field(mutate, field):
    msg = _good_msg()
    mutate(msg)
    with pytest.raises(TrajectoryError) as e:
        chunk_to_trajectory(msg)
    assert e.value.field == field
    assert field in str(e.value)


def test_a_reward_model_whose_weights_verify_but_do_not_parse_is_a_checkpoint_error():
    """A payload with the right sha256 in a dtype numpy lacks (BF16: safetensors raises KeyError)
    is refused as a CheckpointError naming the model, which observer_policy counts as malformed."""
    import json

    from conftest import grid_reward_model

    from lfl_nodes.core.checkpoint import CheckpointError, sha256
    from lfl_nodes.nodes.conversions import msg_to_reward_model

    head = json.dumps({"reward": {"dtype": "BF16", "shape": [1], "data_offsets": [0, 2]}}).encode()
    data = len(head).to_bytes(8, "little") + head + b"\0\0"
    msg = grid_reward_model(version=4)
    msg.weights, msg.weights_sha256 = data, sha256(data)
    with pytest.raises(CheckpointError, match=r"RewardModel v4 of run 'run': not a valid safetensors payload"):
        msg_to_reward_model(msg)
