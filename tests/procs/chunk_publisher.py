"""Publisher process: sends `count` random TrajectoryChunks once a subscriber has matched."""

import argparse
import sys
from pathlib import Path

import rclpy
from rclpy.duration import Duration

sys.path.insert(0, str(Path(__file__).parent))
from random_chunks import random_trajectories  # noqa: E402

from lfl_msgs.msg import TrajectoryChunk  # noqa: E402
from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC  # noqa: E402
from lfl_nodes.nodes.conversions import trajectory_to_chunks  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--count", type=int, default=100)
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()

rclpy.init()
node = rclpy.create_node("chunk_publisher")
pub = node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
msgs = [
    trajectory_to_chunks(t, run_id="test-run", max_steps=10**6)[0] for t in random_trajectories(args.seed, args.count)
]
while pub.get_subscription_count() == 0:  # discovery, no fixed sleep
    rclpy.spin_once(node, timeout_sec=0.01)
for m in msgs:
    pub.publish(m)
ok = pub.wait_for_all_acked(Duration(seconds=60))
print("SENT", len(msgs), "acked" if ok else "NOT ACKED", flush=True)
node.destroy_node()
rclpy.shutdown()
sys.exit(0 if ok else 1)
