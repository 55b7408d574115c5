"""What publishing costs the learner: core PPO alone vs the learner node publishing every policy's
trajectory (TrajectoryChunk) and LearnerProgress to a subscriber in another process, in one run,
alternating arms -> docs/results/ros_overhead.{md,json}."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.nodes.common import overrides

SUBSCRIBER = """
import rclpy, sys
from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC
rclpy.init(); n = rclpy.create_node("overhead_sub"); got = []
n.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, got.append, TRAJECTORY_QOS, raw=True)
print("READY", flush=True)
try:
    rclpy.spin(n)
except BaseException:
    pass
"""


def core_stamps(cfg: PPOConfig) -> list[float]:
    """perf_counter at the end of every PPO update of the core learner."""
    return [time.perf_counter() for _ in train(cfg)]


def rate(cfg: PPOConfig, stamps: list[float]) -> float:
    """Env steps/s between the first update (warm-up) and the last."""
    return (len(stamps) - 1) * cfg.num_envs * cfg.num_steps / (stamps[-1] - stamps[0])


def core_rate(cfg: PPOConfig) -> float:
    return rate(cfg, core_stamps(cfg))


def node_rate(cfg: PPOConfig, domain_id: int) -> float:
    return rate(cfg, node_stamps(cfg, domain_id))


def node_stamps(cfg: PPOConfig, domain_id: int, on_publish=None) -> list[float]:
    """perf_counter at every policy the learner node publishes (one per update); ``on_publish()``
    runs right after each."""
    from lfl_nodes.nodes.learner import LearnerNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    params = {f: getattr(cfg, f) for f in ("num_envs", "num_steps", "num_updates", "num_minibatches", "seed",
                                           "torch_threads")}  # fmt: skip
    node = LearnerNode(context=ctx, parameter_overrides=overrides(env_id=cfg.env_id, exit_when_done=True, **params))
    stamps = []
    publish = node._publish

    def timed(step):  # wrap the node's publish to time each policy's hand-over
        publish(step)
        stamps.append(time.perf_counter())
        if on_publish is not None:
            on_publish()

    node._publish = timed
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)

    def spin():
        while not node.done:
            ex.spin_once(timeout_sec=0.05)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    th.join()
    ex.shutdown()
    node.close()
    node.destroy_node()
    ctx.try_shutdown()
    return stamps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--updates", type=int, default=6, help="PPO updates per arm and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = int(os.environ.get("ROS_DOMAIN_ID", "212"))
    cfg = PPOConfig(env_id=args.env, num_envs=8, num_minibatches=8, num_updates=args.updates)
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], stdout=subprocess.PIPE, text=True,
                           env={**os.environ, "ROS_DOMAIN_ID": str(domain)})  # fmt: skip
    assert sub.stdout.readline().strip() == "READY"
    core, ros = [], []
    try:
        for r in range(args.rounds):
            print(f"round {r + 1}/{args.rounds}: core PPO alone ...", flush=True)
            core.append(core_rate(cfg))
            print(f"  {core[-1]:.0f} env steps/s; learner node publishing ...", flush=True)
            ros.append(node_rate(cfg, domain))
            print(f"  {ros[-1]:.0f} env steps/s", flush=True)
    finally:
        sub.terminate()
        sub.wait(timeout=10)
    data = {"core_steps_per_s": float(np.mean(core)), "with_ros_steps_per_s": float(np.mean(ros)),
            "ratio": float(np.mean(ros) / np.mean(core)), "rounds": {"core": core, "with_ros": ros},
            "env": args.env, "updates_per_arm": args.updates}  # fmt: skip
    body = f"""# ROS overhead: the learner with and without publishing

Core PPO ({args.env}, 8 envs x 2048 steps, paper hyperparameters otherwise) alone, and the same PPO in the
learner node publishing each policy's 2048-step trajectory and LearnerProgress to a subscriber in another
process; {args.rounds} alternating rounds of {args.updates} updates each (the first update of each arm is
warm-up).

{
        markdown_table(
            ["arm", "env steps/s"],
            [["core PPO alone", data["core_steps_per_s"]], ["learner node, publishing", data["with_ros_steps_per_s"]]],
        )
    }

Ratio **{data["ratio"]:.3f}** (target >= 0.97).
"""
    md = write_results("ros_overhead", data, body, Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
