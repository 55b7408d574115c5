"""observer_status: print the observer's status service answer, or with --policy the observer
policy's (there is no ros2 CLI here)."""

from __future__ import annotations

import argparse
import sys

import rclpy

from lfl_msgs.srv import ObserverPolicyStatus, ObserverStatus
from lfl_nodes.nodes.common import POLICY_STATUS_SERVICE, STATUS_SERVICE, apply_network_rule


def query_status(node, timeout: float = 10.0, srv_type=ObserverStatus, service: str = STATUS_SERVICE):
    """The answer of ``service`` (the observer's status by default, the observer policy's with
    ObserverPolicyStatus and POLICY_STATUS_SERVICE); TimeoutError when none comes."""
    client = node.create_client(srv_type, service)
    if not client.wait_for_service(timeout_sec=timeout):
        raise TimeoutError(f"service {service} not available after {timeout} s")
    future = client.call_async(srv_type.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError(f"no answer from {service} in {timeout} s")
    return future.result()


def _counts(reasons, counts) -> str:
    return ", ".join(f"{k}={v}" for k, v in zip(reasons, counts, strict=True) if v) or "none"


def format_status(r: ObserverStatus.Response) -> str:
    return (
        f"run_id: {r.run_id or '-'}\n"
        f"complete policies: {list(r.complete_policies)}\n"
        f"partial policies: {list(r.partial_policies)}\n"
        f"buffered steps: {r.buffered_steps}\n"
        f"accepted chunks: {r.accepted_chunks}\n"
        f"rejected: {_counts(r.rejected_reasons, r.rejected_counts)}\n"
        f"latest reward model version: {r.latest_version}\n"
        f"inference running: {r.inference_running}"
    )


def format_policy_status(r: ObserverPolicyStatus.Response) -> str:
    return (
        f"reward model version: {r.version}\n"
        f"accepted reward models: {r.accepted_models}\n"
        f"refused: {_counts(r.refused_reasons, r.refused_counts)}\n"
        f"progress messages: {r.progress_messages}"
    )


def main(args=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the service")
    ap.add_argument("--policy", action="store_true", help="the observer policy's status (reward models refused)")
    ns, ros_args = ap.parse_known_args(args if args is not None else sys.argv[1:])
    apply_network_rule()
    rclpy.init(args=["observer_status", *ros_args])
    node = rclpy.create_node("observer_status")
    try:
        if ns.policy:
            print(format_policy_status(query_status(node, ns.timeout, ObserverPolicyStatus, POLICY_STATUS_SERVICE)))
        else:
            print(format_status(query_status(node, ns.timeout)))
    except TimeoutError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        node.destroy_node()
        rclpy.shutdown()
