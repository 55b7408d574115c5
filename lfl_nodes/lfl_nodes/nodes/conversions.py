"""Fast numpy <-> lfl_msgs conversion.

rclpy converts a numpy array assigned to a ``float32[]`` field element by element (4.5 ms for
2048x17); an ``array.array`` built with ``frombytes`` is ~100x faster, and ``np.frombuffer`` on
receive is a zero-copy view. Every received chunk is validated here: a bad one raises
``TrajectoryError`` naming the field, so nodes can count and drop it.
"""

from __future__ import annotations

import array
import itertools
import json
import math

import numpy as np

from lfl_msgs.msg import RewardModel, TrajectoryChunk
from lfl_nodes.core.checkpoint import CheckpointError, RewardHeader, decode_tensors, sha256
from lfl_nodes.core.trajectory import Trajectory, TrajectoryError

MAX_JSON_CHARS = 1 << 20  # an architecture is a few hundred characters; refuse before parsing


def _typed_array(x: np.ndarray, dtype, typecode: str) -> array.array:
    out = array.array(typecode)
    x = np.ascontiguousarray(x, dtype=dtype)
    if x.size:  # memoryview cannot cast an empty view
        out.frombytes(memoryview(x).cast("B"))
    return out


def f32(x: np.ndarray) -> array.array:
    """float32 ``array.array`` of x's bytes (the fast path into a ``float32[]`` field)."""
    return _typed_array(x, np.float32, "f")


def f64(x: np.ndarray) -> array.array:
    """float64 ``array.array`` of x's bytes (the fast path into a ``float64[]`` field)."""
    return _typed_array(x, np.float64, "d")


def u8(x: np.ndarray) -> bytes:
    """Bytes for a ``uint8[]`` field."""
    return np.ascontiguousarray(x, dtype=np.uint8).tobytes()


def _view(field: str, data, dtype) -> np.ndarray:
    try:
        return np.frombuffer(data, dtype=dtype)
    except (TypeError, ValueError) as e:  # e.g. a list or a wrongly sized buffer
        try:
            return np.asarray(data, dtype=dtype)
        except (TypeError, ValueError):
            raise TrajectoryError(field, f"cannot read as {np.dtype(dtype).name}: {e}") from e


def trajectory_to_chunks(traj: Trajectory, run_id: str, max_steps: int = 2048, stamp=None) -> list[TrajectoryChunk]:
    """One message per ``max_steps`` steps; the last has ``last_chunk`` set."""
    pieces = traj.split(max_steps)
    msgs = []
    for i, p in enumerate(pieces):
        m = TrajectoryChunk()
        if stamp is not None:
            m.header.stamp = stamp
        m.run_id = run_id
        m.policy_index = int(traj.policy_index)
        m.env_index = int(traj.env_index)
        m.chunk_index = i
        m.last_chunk = i == len(pieces) - 1
        m.obs_dim, m.act_dim, m.num_steps = traj.obs_dim, traj.act_dim, p.num_steps
        m.num_states, m.num_actions = int(traj.num_states), int(traj.num_actions)
        m.observations = f32(p.observations)
        m.next_observations = f32(p.next_observations)
        m.actions = f32(p.actions)
        m.terminated = u8(p.terminated)
        m.truncated = u8(p.truncated)
        m.obs_mean = f64(traj.obs_mean)
        m.obs_var = f64(traj.obs_var)
        m.obs_count = float(traj.obs_count)
        msgs.append(m)
    return msgs


def chunk_to_trajectory(msg: TrajectoryChunk) -> Trajectory:
    """Validated arrays of one chunk (views into the message's buffers, not copies).

    Raises TrajectoryError naming the first inconsistent field.
    """
    n, d, a = int(msg.num_steps), int(msg.obs_dim), int(msg.act_dim)
    if not msg.run_id:
        raise TrajectoryError("run_id", "empty")
    if d == 0:
        raise TrajectoryError("obs_dim", "must be > 0")
    if a == 0:
        raise TrajectoryError("act_dim", "must be > 0")
    arrays = {}
    for name, width, dtype, matrix in (
        ("observations", d, np.float32, True),
        ("next_observations", d, np.float32, True),
        ("actions", a, np.float32, True),
        ("terminated", 1, np.uint8, False),
        ("truncated", 1, np.uint8, False),
    ):
        v = _view(name, getattr(msg, name), dtype)
        if v.size != n * width:
            raise TrajectoryError(name, f"length {v.size} != num_steps x dim = {n} x {width} = {n * width}")
        arrays[name] = v.reshape(n, width) if matrix else v
    for name in ("terminated", "truncated"):
        if arrays[name].size and arrays[name].max() > 1:
            raise TrajectoryError(name, "flags must be 0 or 1")
    traj = Trajectory(
        arrays["observations"],
        arrays["next_observations"],
        arrays["actions"],
        arrays["terminated"].astype(bool),
        arrays["truncated"].astype(bool),
        policy_index=int(msg.policy_index),
        env_index=int(msg.env_index),
        num_states=int(msg.num_states),
        num_actions=int(msg.num_actions),
        obs_mean=_view("obs_mean", msg.obs_mean, np.float64),
        obs_var=_view("obs_var", msg.obs_var, np.float64),
        obs_count=float(msg.obs_count),
    )
    if not np.isfinite(traj.obs_count) or traj.obs_count < 0:
        raise TrajectoryError("obs_count", f"must be finite and >= 0, got {traj.obs_count}")
    return traj.validate()


def reward_model_to_msg(header: RewardHeader, weights: bytes, policy: bytes = b"") -> RewardModel:
    m = RewardModel()
    m.run_id, m.env_id, m.version = header.run_id, header.env_id, int(header.version)
    m.policy_indices = [int(i) for i in header.policy_indices]
    m.architecture_json = json.dumps(header.architecture)
    m.obs_mean, m.obs_var, m.obs_count = (
        f64(np.asarray(header.obs_mean)),
        f64(np.asarray(header.obs_var)),
        float(header.obs_count),
    )
    m.weights = weights
    m.weights_sha256 = header.sha256 or sha256(weights)
    m.loss_names = list(header.losses)
    m.loss_values = [float(v) for v in header.losses.values()]
    m.policy_architecture_json = json.dumps(header.policy_architecture) if policy else ""
    m.policy_weights = policy
    m.policy_sha256 = (header.policy_sha256 or sha256(policy)) if policy else ""
    return m


def msg_to_reward_model(msg: RewardModel) -> tuple[RewardHeader, dict, dict]:
    """Verify checksums and decode. Raises CheckpointError naming the problem."""
    what = f"RewardModel v{msg.version} of run {msg.run_id!r}"
    for name in ("architecture_json", "policy_architecture_json"):
        if len(getattr(msg, name)) > MAX_JSON_CHARS:
            raise CheckpointError(f"{what}: {name} is over {MAX_JSON_CHARS} characters")
    try:
        arch = json.loads(msg.architecture_json)
        policy_arch = json.loads(msg.policy_architecture_json) if msg.policy_architecture_json else {}
    except (ValueError, RecursionError) as e:  # deep nesting raises RecursionError, not a JSONDecodeError
        raise CheckpointError(f"{what}: architecture_json is not JSON ({type(e).__name__}: {e})") from e
    if not isinstance(arch, dict) or not isinstance(policy_arch, dict):
        raise CheckpointError(f"{what}: architecture_json and policy_architecture_json must be JSON objects")
    indices = list(msg.policy_indices)
    if len(indices) < 2 or any(b <= a for a, b in itertools.pairwise(indices)):
        raise CheckpointError(f"{what}: policy_indices must be at least 2, strictly increasing (got {indices[:8]})")
    n = len(msg.obs_mean)
    if len(msg.obs_var) != n or not all(map(math.isfinite, [*msg.obs_mean, *msg.obs_var, msg.obs_count])):
        raise CheckpointError(f"{what}: obs_mean / obs_var must have the same length and be finite")
    if any(v < 0 for v in msg.obs_var) or msg.obs_count < 0:
        raise CheckpointError(f"{what}: obs_var and obs_count must be >= 0")
    if len(msg.loss_names) != len(msg.loss_values):
        raise CheckpointError(f"{what}: {len(msg.loss_names)} loss names but {len(msg.loss_values)} values")
    tensors = decode_tensors(bytes(msg.weights), msg.weights_sha256, what)
    policy = (
        decode_tensors(bytes(msg.policy_weights), msg.policy_sha256, what + " policy") if msg.policy_weights else {}
    )
    header = RewardHeader(
        run_id=msg.run_id, env_id=msg.env_id, version=int(msg.version), policy_indices=list(msg.policy_indices),
        architecture=arch, losses=dict(zip(msg.loss_names, msg.loss_values, strict=True)),
        obs_mean=list(msg.obs_mean), obs_var=list(msg.obs_var), obs_count=float(msg.obs_count),
        sha256=msg.weights_sha256, policy_architecture=policy_arch, policy_sha256=msg.policy_sha256,
    )  # fmt: skip
    return header, tensors, policy
