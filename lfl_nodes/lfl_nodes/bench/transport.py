"""Cross-process TrajectoryChunk transport: throughput and latency, chunked vs one step per message.

The publisher runs here; the subscriber is a second OS process (``--role sub``). Latency uses the
header stamp (both processes read the same system clock). Phases:
  burst   N chunks of the learner's chunk_steps steps of its env (by default lfl_nodes/config/
          mujoco_halfcheetah.yaml: 2048 HalfCheetah steps, obs 17, act 6) as fast as reliable QoS allows;
  paced   chunks at a fixed rate well below capacity, for unloaded latency;
  step    one step per message, the design alternative.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.duration import Duration

from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.bench.params import add_params_args, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.provenance import shown_path
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.vector_env import env_dims
from lfl_nodes.nodes.common import TRAJECTORY_QOS, apply_network_rule
from lfl_nodes.nodes.conversions import trajectory_to_chunks
from lfl_nodes.nodes.learner import LearnerNodeConfig

TOPIC = "lfl/bench/transport"


def _msg(steps: int, obs_dim: int, act_dim: int, seed: int) -> TrajectoryChunk:
    rng = np.random.default_rng(seed)
    t = Trajectory(
        rng.standard_normal((steps, obs_dim)).astype(np.float32),
        rng.standard_normal((steps, obs_dim)).astype(np.float32),
        rng.standard_normal((steps, act_dim)).astype(np.float32),
        np.zeros(steps, bool), np.zeros(steps, bool),
    )  # fmt: skip
    return trajectory_to_chunks(t, "bench", max_steps=max(steps, 1))[0]


def subscriber(args) -> None:
    rclpy.init()
    node = rclpy.create_node("bench_transport_sub")
    phases: dict[str, list] = {}

    def on_msg(m: TrajectoryChunk):
        now = time.time_ns()
        sent = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        phases.setdefault(m.header.frame_id, []).append((now, now - sent, m.num_steps))

    node.create_subscription(TrajectoryChunk, TOPIC, on_msg, TRAJECTORY_QOS)
    print("READY", flush=True)
    expected = json.loads(args.expect)
    while any(len(phases.get(k, [])) < n for k, n in expected.items()):
        rclpy.spin_once(node, timeout_sec=0.5)
    out = {}
    for k, rows in phases.items():
        a = np.array(rows, dtype=np.float64)
        out[k] = {"recv_ns": a[:, 0].tolist(), "lat_ns": a[:, 1].tolist(), "steps": int(a[:, 2].sum())}
    Path(args.out).write_text(json.dumps(out))
    node.destroy_node()
    rclpy.shutdown()


def _publish(node, pub, msg: TrajectoryChunk, n: int, phase: str, rate_hz: float = 0.0) -> None:
    msg.header.frame_id = phase
    period = 1.0 / rate_hz if rate_hz else 0.0
    t0 = time.perf_counter()
    for i in range(n):
        if period:
            while time.perf_counter() < t0 + i * period:
                time.sleep(0.0002)
        ns = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
        pub.publish(msg)
    if not pub.wait_for_all_acked(Duration(seconds=120)):
        raise RuntimeError(f"phase {phase}: not all messages acknowledged")


def settings(args: argparse.Namespace) -> tuple[str, int, int, int]:
    """(env_id, chunk steps, obs size, action size): the chunks the params file's learner sends."""
    sections = read_args(args, ("learner",))
    node = section_config(sections, "learner", LearnerNodeConfig)
    if node.env_id == "gridworld":
        raise SystemExit("error: the transport bench sends a MuJoCo learner's chunks; the file's env is the grid world")
    return (node.env_id, node.chunk_steps, *env_dims(node.env_id)[:2])


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_params_args(ap, "mujoco_halfcheetah.yaml")
    ap.add_argument("--role", choices=["pub", "sub"], default="pub",
                    help="pub: the bench (it starts its sub itself); sub: the subscriber process")  # fmt: skip
    ap.add_argument("--chunks", type=int, default=2000, help="burst phase size")
    ap.add_argument("--paced", type=int, default=300, help="paced phase size")
    ap.add_argument("--paced-hz", type=float, default=100.0, help="paced phase: chunks per second")
    ap.add_argument("--steps", type=int, default=20000, help="one-step-per-message phase size")
    ap.add_argument("--expect", default="{}", help="sub: messages to wait for per phase, as JSON (set by pub)")
    ap.add_argument("--out", default="", help="sub: where its receive times go (set by pub)")
    return ap


def _publish_to_subscriber(args: argparse.Namespace, chunk: TrajectoryChunk, step: TrajectoryChunk) -> dict:
    """The three phases published to a subscriber process; what it measured (receive times and latencies)."""
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"lfl_bench_transport_{os.getpid()}.json"
    expect = json.dumps({"burst": args.chunks, "paced": args.paced, "step": args.steps})
    sub = subprocess.Popen(
        [sys.executable, "-m", "lfl_nodes.bench.transport", "--role", "sub", "--expect", expect, "--out", str(tmp)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert sub.stdout.readline().strip() == "READY"
    rclpy.init()
    node = rclpy.create_node("bench_transport_pub")
    pub = node.create_publisher(TrajectoryChunk, TOPIC, TRAJECTORY_QOS)
    while pub.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.01)
    print(f"burst: {args.chunks} chunks of {chunk.num_steps} steps ...", flush=True)
    _publish(node, pub, chunk, args.chunks, "burst")
    print(f"paced: {args.paced} chunks at {args.paced_hz} Hz ...", flush=True)
    _publish(node, pub, chunk, args.paced, "paced", args.paced_hz)
    print(f"step: {args.steps} one-step messages ...", flush=True)
    _publish(node, pub, step, args.steps, "step")
    sub.wait(timeout=300)
    node.destroy_node()
    rclpy.shutdown()
    r = json.loads(tmp.read_text())
    tmp.unlink()
    return r


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.role == "sub":
        subscriber(args)
        return 0

    apply_network_rule()  # localhost discovery, the project's DDS profile
    env_id, chunk_steps, obs_dim, act_dim = settings(args)
    chunk = _msg(chunk_steps, obs_dim, act_dim, 0)
    r = _publish_to_subscriber(args, chunk, _msg(1, obs_dim, act_dim, 1))

    def rate(phase):
        t = np.array(r[phase]["recv_ns"]) / 1e9
        return (len(t) - 1) / (t[-1] - t[0])

    size_mb = len(bytes(chunk.observations)) * 2 / 1e6 + len(bytes(chunk.actions)) / 1e6 + 2 * chunk_steps / 1e6
    burst_lat = np.array(r["burst"]["lat_ns"]) / 1e6
    paced_lat = np.array(r["paced"]["lat_ns"]) / 1e6
    data = {
        "chunks_per_s": rate("burst"),
        "mb_per_s": rate("burst") * size_mb,
        "steps_per_s": rate("burst") * chunk_steps,
        "p50_ms": float(np.percentile(paced_lat, 50)),
        "p99_ms": float(np.percentile(paced_lat, 99)),
        "burst_p50_ms": float(np.percentile(burst_lat, 50)),
        "burst_p99_ms": float(np.percentile(burst_lat, 99)),
        "per_step_msgs_per_s": rate("step"),
        "chunk_mb": size_mb,
        "settings": vars(args)
        | {
            "env": env_id,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "chunk_steps": chunk_steps,
            "qos": "RELIABLE+KEEP_ALL",
            "params_file": shown_path(args.params_file),
        },
    }
    for k in ("role", "expect", "out", "results_dir"):
        data["settings"].pop(k)
    md = write_results("transport", data, _page(data), Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


def _page(data: dict) -> str:
    """The markdown page of ``data`` (what main writes to transport.json)."""
    s = data["settings"]
    chunk_steps = s["chunk_steps"]
    table = markdown_table(
        ["design", "messages/s", "env steps/s", "MB/s", "latency p50 ms", "latency p99 ms"],
        [
            [f"{chunk_steps}-step chunk, burst", data["chunks_per_s"], data["steps_per_s"], data["mb_per_s"],
             data["burst_p50_ms"], data["burst_p99_ms"]],
            [f"{chunk_steps}-step chunk, paced {s['paced_hz']:g} Hz", "-", "-", "-", data["p50_ms"], data["p99_ms"]],
            ["1 step per message, burst", data["per_step_msgs_per_s"], data["per_step_msgs_per_s"], "-", "-", "-"],
        ],
    )  # fmt: skip
    return (
        "# Transport: TrajectoryChunk across two processes (Fast DDS, RELIABLE + KEEP_ALL)\n\n"
        f"{s['env']} sizes (obs {s['obs_dim']}, act {s['act_dim']}), {data['chunk_mb']:.3f} MB per {chunk_steps}-step "
        "chunk. Target: >= 100 chunks/s.\n"
        "Burst latency includes queueing behind the burst; the paced row is the unloaded latency.\n\n"
        f"{table}\n\n"
        f"Chunking carries {data['steps_per_s'] / data['per_step_msgs_per_s']:.0f}x more env steps per second "
        "than one step per message.\n"
    )


if __name__ == "__main__":
    raise SystemExit(main())
