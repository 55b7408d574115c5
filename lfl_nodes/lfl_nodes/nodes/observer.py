"""observer node (placeholder until Algorithm 1 lands): validates and buffers every chunk,
counts rejects by reason, and answers the status service."""

from __future__ import annotations

from dataclasses import dataclass

from rclpy.node import Node

from lfl_msgs.msg import TrajectoryChunk
from lfl_msgs.srv import ObserverStatus, TriggerInference
from lfl_nodes.core.buffer import REJECT_REASONS, ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.trajectory import TrajectoryError
from lfl_nodes.nodes.common import (
    STATUS_SERVICE,
    TRAJECTORY_QOS,
    TRAJECTORY_TOPIC,
    TRIGGER_SERVICE,
    declare_config,
    spin_node,
)
from lfl_nodes.nodes.conversions import chunk_to_trajectory


@dataclass
class ObserverNodeConfig:
    run_id: str = ""
    env_index: int = -1


class ObserverNode(Node):
    def __init__(self):
        super().__init__("observer")
        self.cfg = declare_config(self, ObserverNodeConfig)
        self.buffer = TrajectoryBuffer(self.cfg.run_id, self.cfg.env_index)
        self.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, self.on_chunk, TRAJECTORY_QOS)
        self.create_service(ObserverStatus, STATUS_SERVICE, self.on_status)
        self.create_service(TriggerInference, TRIGGER_SERVICE, self.on_trigger)

    def on_chunk(self, msg: TrajectoryChunk):
        try:
            piece = chunk_to_trajectory(msg)
            done = self.buffer.add(msg.run_id, msg.chunk_index, msg.last_chunk, piece)
        except TrajectoryError as e:
            err = self.buffer.reject_malformed(e)
            self.get_logger().warning(f"dropped chunk: {err}")
            return
        except ChunkRejected as e:
            self.get_logger().warning(f"dropped chunk: {e}")
            return
        if done is not None:
            self.get_logger().info(f"policy {done.policy_index}: {done.num_steps} steps buffered")

    def on_status(self, request, response):
        b = self.buffer
        response.run_id = b.run_id
        response.complete_policies = b.complete_policies()
        response.partial_policies = b.partial_policies()
        response.buffered_steps = b.buffered_steps()
        response.rejected_reasons = list(REJECT_REASONS)
        response.rejected_counts = [b.rejected[r] for r in REJECT_REASONS]
        response.accepted_chunks = b.accepted_chunks
        response.latest_version = 0
        response.inference_running = False
        return response

    def on_trigger(self, request, response):
        response.accepted = False
        response.message = "Algorithm 1 is not wired into this placeholder observer yet"
        return response


def main(args=None):
    raise SystemExit(spin_node(ObserverNode, args))
