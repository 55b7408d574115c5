"""A node that spins until a signal stops it and says, in close(), whether its context is still up."""

import rclpy
from rclpy.node import Node

from lfl_nodes.nodes.common import spin_node


class CtrlCNode(Node):
    def __init__(self):
        super().__init__("ctrl_c_node")
        self.timer = self.create_timer(0.05, self.tick)

    def tick(self):
        print("spinning", flush=True)
        self.destroy_timer(self.timer)

    def close(self):
        print(f"context up at close: {rclpy.ok()}", flush=True)


raise SystemExit(spin_node(CtrlCNode))
