"""Subscriber process: receives `count` TrajectoryChunks and saves their arrays in order."""

import argparse

import numpy as np
import rclpy

from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC
from lfl_nodes.nodes.conversions import chunk_to_trajectory

ap = argparse.ArgumentParser()
ap.add_argument("--count", type=int, default=100)
ap.add_argument("--out", required=True)
args = ap.parse_args()

rclpy.init()
node = rclpy.create_node("chunk_subscriber")
received = []
node.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, received.append, TRAJECTORY_QOS)
print("READY", flush=True)
while len(received) < args.count:
    rclpy.spin_once(node, timeout_sec=0.1)
arrays = {}
for i, m in enumerate(received):
    t = chunk_to_trajectory(m)
    for name in (
        "observations",
        "next_observations",
        "actions",
        "terminated",
        "truncated",
        "obs_mean",
        "obs_var",
    ):
        arrays[f"{i}/{name}"] = np.array(getattr(t, name))
    arrays[f"{i}/meta"] = np.array(
        [t.policy_index, t.env_index, t.obs_count, m.chunk_index, m.last_chunk], dtype=np.float64
    )
np.savez(args.out, **arrays)
print("RECEIVED", len(received), flush=True)
node.destroy_node()
rclpy.shutdown()
