"""Bag throughput: TrajectoryChunk (2048 HalfCheetah steps) written to and read from MCAP with
rosbags, and what recording costs a learner -> docs/results/bags.{md,json}.

The learner ratio compares the core PPO learner (HalfCheetah-v5, 8 envs) alone with the learner
node publishing to a ``bag_record`` process that writes every lfl topic to an MCAP bag, in
alternating rounds of one run; the bag is then read back to check that nothing was lost.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rclpy.serialization import serialize_message

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.bench.ros_overhead import core_rate, node_rate
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.nodes.bag_io import BagWriter, read_bag
from lfl_nodes.nodes.common import TRAJECTORY_TOPIC
from lfl_nodes.nodes.conversions import trajectory_to_chunks


def _chunk_bytes(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    t = Trajectory(f32(2048, 17), f32(2048, 17), f32(2048, 6), np.zeros(2048, bool), np.zeros(2048, bool),
                   obs_mean=np.zeros(17), obs_var=np.ones(17), obs_count=1.0)  # fmt: skip
    return serialize_message(trajectory_to_chunks(t, "bench")[0])


def _recorded_rate(cfg: PPOConfig, domain: int, bag: Path) -> float:
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    rec = subprocess.Popen([sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import record_main; record_main()",
                            "--ros-args", "-p", f"output:={bag}"], env=env)  # fmt: skip
    try:
        rate = node_rate(cfg, domain)  # the learner starts once the recorder's subscription matched
    finally:
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    chunks = sum(1 for m in read_bag(bag) if m.topic == TRAJECTORY_TOPIC)
    if chunks != cfg.num_updates:
        raise RuntimeError(f"{bag}: {chunks} trajectory chunks recorded, expected {cfg.num_updates}")
    return rate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--chunks", type=int, default=2000)
    ap.add_argument("--learner-updates", type=int, default=6, help="PPO updates per arm and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="lfl_bench_bags_"))
    try:
        raw = _chunk_bytes(0)
        mb = len(raw) / 1e6
        t0 = time.perf_counter()
        with BagWriter(tmp / "bag") as w:
            for i in range(args.chunks):
                w.write(TRAJECTORY_TOPIC, i, raw)
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        n = 0
        for m in read_bag(tmp / "bag"):
            m.decode(tmp / "bag")
            n += 1
        read_s = time.perf_counter() - t0
        assert n == args.chunks

        # Learner alone vs the learner node recorded by bag_record in another process.
        cfg = PPOConfig(env_id="HalfCheetah-v5", num_envs=8, num_minibatches=8, num_updates=args.learner_updates)
        domain = int(os.environ.get("ROS_DOMAIN_ID", "213"))
        alone, recording = [], []
        for r in range(args.rounds):
            print(f"round {r + 1}/{args.rounds}: core PPO alone ...", flush=True)
            alone.append(core_rate(cfg))
            print(f"  {alone[-1]:.0f} env steps/s; learner node recorded by bag_record ...", flush=True)
            recording.append(_recorded_rate(cfg, domain, tmp / f"recorded_{r}"))
            print(f"  {recording[-1]:.0f} env steps/s", flush=True)
        ratio = float(np.mean(recording) / np.mean(alone))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    data = {
        "write_mb_per_s": args.chunks * mb / write_s,
        "read_mb_per_s": args.chunks * mb / read_s,
        "steps_per_s_write": args.chunks * 2048 / write_s,
        "steps_per_s_read": args.chunks * 2048 / read_s,
        "learner_ratio_with_recording": ratio,
        "learner_steps_per_s_alone": float(np.mean(alone)),
        "learner_steps_per_s_recording": float(np.mean(recording)),
        "learner_rounds": {"alone": alone, "recording": recording},
        "chunk_mb": mb,
        "chunks": args.chunks,
    }
    table = markdown_table(["what", "MB/s", "env steps/s"], [
        ["write (MCAP, rosbags)", data["write_mb_per_s"], data["steps_per_s_write"]],
        ["read + deserialise", data["read_mb_per_s"], data["steps_per_s_read"]],
    ])  # fmt: skip
    body = f"""# Bags: TrajectoryChunk throughput ({args.chunks} chunks of 2048 HalfCheetah steps, {mb:.3f} MB each)

{table}

Learner (HalfCheetah-v5, 8 envs x 2048 steps, {args.learner_updates} updates per arm, {args.rounds} alternating
rounds): core PPO alone {data["learner_steps_per_s_alone"]:.0f} env steps/s; the learner node while a
`bag_record` process records every lfl topic {data["learner_steps_per_s_recording"]:.0f}: ratio **{ratio:.3f}**
(target >= 0.97). Every recorded bag was read back: all {args.learner_updates} trajectories present.
"""
    md = write_results("bags", data, body, Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
