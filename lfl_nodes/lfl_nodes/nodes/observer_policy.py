"""observer_policy node: acts on the recovered reward, switching to each newer RewardModel.

It verifies every model's sha256 and dims before use (a bad one is refused with a log line and
counted), and publishes ObserverProgress scored on the TRUE reward, with the behaviour-cloning
baseline (the cloned last observed policy) beside it.

Grid world: the observer's policy is the soft-optimal policy of the recovered reward under the
true dynamics (alpha = 0.3), as in the paper; it takes milliseconds, so it runs in the callback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Header

from lfl_msgs.msg import ObserverProgress, RewardModel
from lfl_nodes.core.checkpoint import CheckpointError
from lfl_nodes.core.evaluation import grid_observer_policy, grid_score
from lfl_nodes.core.gridworld import make_gridworld
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    OBSERVER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
    declare_config,
    spin_node,
)
from lfl_nodes.nodes.conversions import msg_to_reward_model


@dataclass
class ObserverPolicyConfig:
    env_id: str = "gridworld"  # the environment the observer acts in
    run_id: str = ""  # only use models fitted on this learner run ("" = any)
    wait_for_progress_subscribers: int = 0  # act once this many ObserverProgress subscribers matched


class ObserverPolicyNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("observer_policy", **node_kwargs)
        self.cfg = declare_config(self, ObserverPolicyConfig)
        if self.cfg.env_id != "gridworld":
            raise ValueError(f"env_id {self.cfg.env_id!r}: only 'gridworld' is available until the observer PPO lands")
        self.world = make_gridworld()
        self.version = 0
        self.policy: np.ndarray | None = None
        self.history: list[ObserverProgress] = []
        self.refused = 0
        self.progress = self.create_publisher(ObserverProgress, OBSERVER_PROGRESS_TOPIC, PROGRESS_QOS)
        self.pending: list[RewardModel] = []
        self.create_subscription(RewardModel, REWARD_MODEL_TOPIC, self.pending.append, LATCHED_QOS)
        self.create_timer(0.02, self._drain)
        self.get_logger().info(f"waiting for reward models on {REWARD_MODEL_TOPIC}")

    def _refuse(self, msg: RewardModel, why: str) -> None:
        self.refused += 1
        self.get_logger().error(f"refused reward model v{msg.version} of run {msg.run_id!r}: {why}")

    def _drain(self) -> None:
        # Transient-local progress did not always reach a subscriber that matched after it was
        # published (Fast DDS 2.14 here), so a demo can ask the node to wait for its watcher.
        if self.progress.get_subscription_count() < self.cfg.wait_for_progress_subscribers:
            return
        while self.pending:
            self.on_model(self.pending.pop(0))

    def on_model(self, msg: RewardModel) -> None:
        if self.cfg.run_id and msg.run_id != self.cfg.run_id:
            return self._refuse(msg, f"foreign run (following {self.cfg.run_id!r})")
        if msg.version <= self.version:
            return self._refuse(msg, f"not newer than v{self.version}")
        try:
            header, tensors, policy = msg_to_reward_model(msg)
        except CheckpointError as e:
            return self._refuse(msg, str(e))
        S, A = self.world.num_states, self.world.num_actions
        arch = header.architecture
        if arch.get("kind") != "tabular" or (arch.get("num_states"), arch.get("num_actions")) != (S, A):
            return self._refuse(msg, f"architecture {arch} does not fit the {S}x{A} grid world")
        reward = tensors.get("reward")
        if reward is None or reward.shape != (S, A) or not np.all(np.isfinite(reward)):
            return self._refuse(msg, f"reward tensor must be finite with shape {(S, A)}")
        self.policy = grid_observer_policy(self.world, reward)
        score = grid_score(self.world, self.policy)
        bc = policy.get("policy")
        bc_ok = bc is not None and bc.shape == (S, A) and np.allclose(bc.sum(axis=1), 1.0)
        bc_score = grid_score(self.world, bc) if bc_ok else math.nan
        p = ObserverProgress(
            header=Header(stamp=self.get_clock().now().to_msg()), run_id=header.run_id,
            reward_model_version=header.version,
            reward_model_num_policies=len(header.policy_indices), update_index=len(self.history) + 1, env_steps=0,
            return_mean=score, return_std=0.0, num_episodes=0, bc_return_mean=bc_score,
        )  # fmt: skip
        self.history.append(p)
        self.version = header.version
        self.progress.publish(p)
        self.get_logger().info(
            f"reward model v{header.version} (policies {header.policy_indices[0]}..{header.policy_indices[-1]}): "
            f"observer J = {score:.3f}, behaviour cloning J = {bc_score:.3f}"
        )


def main(args=None):
    raise SystemExit(spin_node(ObserverPolicyNode, args))
