"""observer_policy node (placeholder until the observer's PPO lands): waits for RewardModel
messages and checks their sha256."""

from __future__ import annotations

import hashlib

from rclpy.node import Node

from lfl_msgs.msg import RewardModel
from lfl_nodes.nodes.common import LATCHED_QOS, REWARD_MODEL_TOPIC, spin_node


class ObserverPolicyNode(Node):
    def __init__(self):
        super().__init__("observer_policy")
        self.models: list[RewardModel] = []
        self.create_subscription(RewardModel, REWARD_MODEL_TOPIC, self.on_model, LATCHED_QOS)

    def on_model(self, msg: RewardModel):
        digest = hashlib.sha256(bytes(msg.weights)).hexdigest()
        if digest != msg.weights_sha256:
            self.get_logger().error(f"refused reward model v{msg.version}: sha256 mismatch")
            return
        self.models.append(msg)
        self.get_logger().info(f"reward model v{msg.version} received ({len(msg.weights)} bytes)")


def main(args=None):
    raise SystemExit(spin_node(ObserverPolicyNode, args))
