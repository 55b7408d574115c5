"""A node whose close() takes a while: a Ctrl-C that arrives during it must not cut the cleanup short."""

import time

from rclpy.node import Node

from lfl_nodes.nodes.common import spin_node


class SlowCloseNode(Node):
    def __init__(self):
        super().__init__("slow_close_node")
        self.done = False
        self.create_timer(0.1, self.finish)

    def finish(self):
        self.done = True

    def close(self):
        print("closing", flush=True)
        time.sleep(2.0)  # stands in for a fit being cancelled and files being flushed
        print("closed cleanly", flush=True)


raise SystemExit(spin_node(SlowCloseNode))
