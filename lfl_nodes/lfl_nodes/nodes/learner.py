"""learner node (placeholder until the core learners land): publishes synthetic trajectories,
one per policy index, as TrajectoryChunks, then LearnerProgress."""

from __future__ import annotations

import uuid
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node

from lfl_msgs.msg import LearnerProgress, TrajectoryChunk
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.nodes.common import (
    LEARNER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    TRAJECTORY_QOS,
    TRAJECTORY_TOPIC,
    declare_config,
    spin_node,
)
from lfl_nodes.nodes.conversions import trajectory_to_chunks


@dataclass
class SyntheticLearnerConfig:
    env_id: str = "synthetic"
    num_policies: int = 5
    steps_per_policy: int = 2048
    obs_dim: int = 17
    act_dim: int = 6
    chunk_steps: int = 2048
    seed: int = 0
    wait_for_subscribers: int = 1


class LearnerNode(Node):
    def __init__(self):
        super().__init__("learner")
        self.cfg = declare_config(self, SyntheticLearnerConfig)
        self.run_id = uuid.uuid4().hex[:12]
        self.pub = self.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
        self.progress = self.create_publisher(LearnerProgress, LEARNER_PROGRESS_TOPIC, PROGRESS_QOS)
        self.rng = np.random.default_rng(self.cfg.seed)
        self.k = 0
        self.done = False
        self.timer = self.create_timer(0.05, self.step)
        self.get_logger().info(f"run {self.run_id}: {self.cfg}")

    def step(self):
        if self.pub.get_subscription_count() < self.cfg.wait_for_subscribers:
            return
        c = self.cfg
        t = c.steps_per_policy
        traj = Trajectory(
            self.rng.standard_normal((t, c.obs_dim)).astype(np.float32),
            self.rng.standard_normal((t, c.obs_dim)).astype(np.float32),
            self.rng.uniform(-1, 1, (t, c.act_dim)).astype(np.float32),
            np.zeros(t, bool), np.zeros(t, bool), policy_index=self.k,
        )  # fmt: skip
        for m in trajectory_to_chunks(traj, self.run_id, c.chunk_steps):
            self.pub.publish(m)
        p = LearnerProgress(run_id=self.run_id, env_id=c.env_id, policy_index=self.k, env_steps=(self.k + 1) * t)
        self.progress.publish(p)
        self.get_logger().info(f"published policy {self.k} ({t} steps)")
        self.k += 1
        if self.k >= c.num_policies:
            self.timer.cancel()
            self.done = True


def main(args=None):
    raise SystemExit(spin_node(LearnerNode, args))
