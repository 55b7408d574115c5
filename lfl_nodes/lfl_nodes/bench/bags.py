"""Bag throughput: TrajectoryChunk (2048 HalfCheetah steps) written to and read from MCAP with
rosbags, and what recording costs a learner -> docs/results/bags.{md,json}.

The learner ratio compares the core PPO learner (HalfCheetah-v5, 8 envs) alone and with every
update's recorded trajectory written to a bag in the same process, alternating updates so both
see the same machine state. (The MuJoCo learner node does not exist yet; this measures the
recording work itself, not a recorder in a second process.)
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from rclpy.serialization import serialize_message

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig, train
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--chunks", type=int, default=2000)
    ap.add_argument("--learner-updates", type=int, default=6, help="per arm (alone / recording)")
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

        # Learner with and without recording, alternating updates of one run each.
        cfg = PPOConfig(env_id="HalfCheetah-v5", num_envs=8, num_minibatches=8, num_updates=2 * args.learner_updates)
        alone, recording = [], []
        with BagWriter(tmp / "learner_bag") as w:
            t_prev = time.perf_counter()
            for u in train(cfg):
                if u.policy_index % 2:
                    for m in trajectory_to_chunks(u.trajectory, "bench"):
                        w.write(TRAJECTORY_TOPIC, u.policy_index, serialize_message(m))
                now = time.perf_counter()
                (recording if u.policy_index % 2 else alone).append(cfg.num_envs * cfg.num_steps / (now - t_prev))
                t_prev = now
        ratio = float(np.mean(recording[1:]) / np.mean(alone[1:]))  # the first update warms up
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    data = {
        "write_mb_per_s": args.chunks * mb / write_s,
        "read_mb_per_s": args.chunks * mb / read_s,
        "steps_per_s_write": args.chunks * 2048 / write_s,
        "steps_per_s_read": args.chunks * 2048 / read_s,
        "learner_ratio_with_recording": ratio,
        "learner_steps_per_s_alone": float(np.mean(alone[1:])),
        "learner_steps_per_s_recording": float(np.mean(recording[1:])),
        "chunk_mb": mb,
        "chunks": args.chunks,
    }
    table = markdown_table(["what", "MB/s", "env steps/s"], [
        ["write (MCAP, rosbags)", data["write_mb_per_s"], data["steps_per_s_write"]],
        ["read + deserialise", data["read_mb_per_s"], data["steps_per_s_read"]],
    ])  # fmt: skip
    body = f"""# Bags: TrajectoryChunk throughput ({args.chunks} chunks of 2048 HalfCheetah steps, {mb:.3f} MB each)

{table}

Learner (core PPO, HalfCheetah-v5, 8 envs x 2048 steps) env steps/s alone {data["learner_steps_per_s_alone"]:.0f},
while writing each update's trajectory to a bag {data["learner_steps_per_s_recording"]:.0f}: ratio **{ratio:.3f}**
(target >= 0.97). The recording work per update is one 2048-step chunk, ~0.3 MB.
"""
    md = write_results("bags", data, body, Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
