"""A node whose close() never returns: spin_node's shutdown watchdog must still end the process."""

import threading

from rclpy.node import Node

from lfl_nodes.nodes.common import spin_node


class HangingNode(Node):
    def __init__(self):
        super().__init__("hanging_node")
        self.done = False
        self.create_timer(0.1, self.finish)

    def finish(self):
        print("spinning; asking to stop", flush=True)
        self.done = True

    def close(self):
        threading.Event().wait()  # stands in for a DDS teardown that never returns


raise SystemExit(spin_node(HangingNode))
