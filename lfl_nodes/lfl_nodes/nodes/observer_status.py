"""observer_status: print the observer's status service answer (there is no ros2 CLI here)."""

from __future__ import annotations

import argparse
import sys

import rclpy

from lfl_msgs.srv import ObserverStatus
from lfl_nodes.nodes.common import STATUS_SERVICE, apply_network_rule


def query_status(node, timeout: float = 10.0) -> ObserverStatus.Response:
    client = node.create_client(ObserverStatus, STATUS_SERVICE)
    if not client.wait_for_service(timeout_sec=timeout):
        raise TimeoutError(f"service {STATUS_SERVICE} not available after {timeout} s")
    future = client.call_async(ObserverStatus.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError(f"no answer from {STATUS_SERVICE} in {timeout} s")
    return future.result()


def format_status(r: ObserverStatus.Response) -> str:
    rejected = ", ".join(f"{k}={v}" for k, v in zip(r.rejected_reasons, r.rejected_counts, strict=True) if v)
    return (
        f"run_id: {r.run_id or '-'}\n"
        f"complete policies: {list(r.complete_policies)}\n"
        f"partial policies: {list(r.partial_policies)}\n"
        f"buffered steps: {r.buffered_steps}\n"
        f"accepted chunks: {r.accepted_chunks}\n"
        f"rejected: {rejected or 'none'}\n"
        f"latest reward model version: {r.latest_version}\n"
        f"inference running: {r.inference_running}"
    )


def main(args=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the observer's service")
    ns, ros_args = ap.parse_known_args(args if args is not None else sys.argv[1:])
    apply_network_rule()
    rclpy.init(args=["observer_status", *ros_args])
    node = rclpy.create_node("observer_status")
    try:
        print(format_status(query_status(node, ns.timeout)))
    except TimeoutError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        node.destroy_node()
        rclpy.shutdown()
