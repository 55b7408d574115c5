"""Publish any learner's steps to an lfl observer: the learner-side API.

    import rclpy
    from lfl_nodes.nodes.publish import TrajectoryPublisher

    rclpy.init()
    node = rclpy.create_node("my_learner")
    pub = TrajectoryPublisher(node)           # a fresh run id; chunks of 2048 steps
    pub.wait_for_subscribers(1)               # the observer
    for k, policy in enumerate(my_training()):  # once per policy update
        pub.publish(k, obs, next_obs, actions, terminated, truncated)  # that policy's steps

Each call validates the steps (as the observer will), cuts them into TrajectoryChunk messages
tagged (run_id, policy_index, env_index) and, unless ``block=False``, waits until the observer
has acknowledged them: a learner cannot outrun its observer. The node need not be spun for this.
Actions are the policy's samples before any clipping; next_obs is the true next observation
(the terminal one at an episode end, not the reset one); obs are raw, with the learner's
normalisation statistics passed beside them if it has any.
"""

from __future__ import annotations

import time
import uuid

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node

from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.core.faults import kill_point
from lfl_nodes.core.trajectory import Trajectory, check_run_id
from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC
from lfl_nodes.nodes.conversions import trajectory_to_chunks


def steps_to_trajectory(policy_index: int, observations, next_observations, actions, terminated, truncated,
                        env_index: int = 0, obs_mean=None, obs_var=None, obs_count: float = 0.0
                        ) -> Trajectory:  # fmt: skip
    """A learner's arrays (T rows each; actions may be flat for one dimension) as a Trajectory."""
    f32 = lambda x: np.asarray(x if x is not None else [], np.float32)  # noqa: E731
    f64 = lambda x: np.asarray(x if x is not None else [], np.float64)  # noqa: E731
    acts = f32(actions)
    # The statistics stay float64, as the chunk carries them and as the learner node sends its own.
    return Trajectory(f32(observations), f32(next_observations), acts[:, None] if acts.ndim == 1 else acts,
                      np.asarray(terminated, bool), np.asarray(truncated, bool), int(policy_index), int(env_index),
                      obs_mean=f64(obs_mean), obs_var=f64(obs_var), obs_count=float(obs_count))  # fmt: skip


class TrajectoryPublisher:
    def __init__(self, node: Node, run_id: str = "", chunk_steps: int = 2048, topic: str = TRAJECTORY_TOPIC,
                 ack_timeout_s: float = 60.0):  # fmt: skip
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
        self.node, self.chunk_steps, self.ack_timeout_s = node, chunk_steps, ack_timeout_s
        self.run_id = check_run_id(run_id or f"{node.get_name()}-{uuid.uuid4().hex[:8]}")
        self.pub = node.create_publisher(TrajectoryChunk, topic, TRAJECTORY_QOS)
        self.published_chunks = 0

    def wait_for_subscribers(self, n: int = 1, timeout_s: float | None = None) -> bool:
        """Block until ``n`` trajectory subscribers matched (False on timeout)."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while self.pub.get_subscription_count() < n:
            if end is not None and time.monotonic() > end:
                return False
            time.sleep(0.05)
        return True

    def publish(self, policy_index: int, observations, next_observations, actions, terminated, truncated,
                env_index: int = 0, obs_mean=None, obs_var=None, obs_count: float = 0.0,
                block: bool = True) -> int:  # fmt: skip
        """One policy's steps on one env (arrays of T rows); returns the number of chunks sent.
        Raises TrajectoryError (naming the field) on inconsistent input, before anything is sent;
        TimeoutError when ``block`` and the observer did not acknowledge within ack_timeout_s."""
        t = steps_to_trajectory(policy_index, observations, next_observations, actions, terminated, truncated,
                                env_index, obs_mean, obs_var, obs_count)  # fmt: skip
        return self.publish_trajectory(t, block)

    def publish_trajectory(self, t: Trajectory, block: bool = True) -> int:
        """The same for a core.trajectory.Trajectory (the project's learner node calls this)."""
        t.validate()
        policy_index = t.policy_index
        msgs = trajectory_to_chunks(t, self.run_id, self.chunk_steps, self.node.get_clock().now().to_msg())
        for m in msgs:
            kill_point("publish")
            self.pub.publish(m)
        self.published_chunks += len(msgs)
        if block and not self.flush():
            raise TimeoutError(f"the observer did not acknowledge policy {policy_index} within {self.ack_timeout_s} s")
        return len(msgs)

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until every subscriber acknowledged every chunk sent so far."""
        return self.pub.wait_for_all_acked(Duration(seconds=timeout_s if timeout_s is not None else self.ack_timeout_s))
