"""Bag throughput: TrajectoryChunks (by default of 2048 HalfCheetah steps) written to and read from MCAP with
rosbags, and what recording costs a learner -> docs/results/bags.{md,json}.

What recording costs: two learner nodes (the params file's learner; by default
lfl_nodes/config/bench_halfcheetah_8envs.yaml: HalfCheetah-v5, 8 envs, one torch thread; own ROS
domains) run at the same time; one publishes to a plain subscriber process, the other to a
``bag_record`` process writing every lfl topic to an MCAP bag (read back afterwards: nothing may
be missing). Run one after the other, two arms differ by +-20 % from minute to minute on this VM
whatever they do, far more than the 3 % in question; run side by side, both see the same
machine, and the ratio of their rates cancels the drift.
Which learner starts first alternates between rounds. Each rate is an update's env steps over the
median update time inside the window where both ran. Each learner's PPO process is pinned to its
own core and the cores swap every round, as in bench_ros_overhead (``--no-pin`` turns it off).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from rclpy.serialization import serialize_message

from lfl_nodes.bench.params import add_params_args, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.bench.ros_overhead import (
    SUBSCRIBER,
    core_pairs,
    cpu_seconds,
    node_stamps,
    overlap_rates,
    placement_text,
    side_by_side,
)
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.provenance import shown_path
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.vector_env import env_dims
from lfl_nodes.nodes.bag_io import BagWriter, read_bag
from lfl_nodes.nodes.common import TRAJECTORY_TOPIC
from lfl_nodes.nodes.conversions import trajectory_to_chunks
from lfl_nodes.nodes.learner import LearnerNodeConfig


def _chunk_bytes(seed: int, steps: int, obs: int, act: int) -> bytes:
    """One serialised TrajectoryChunk of ``steps`` random steps."""
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    t = Trajectory(f32(steps, obs), f32(steps, obs), f32(steps, act), np.zeros(steps, bool), np.zeros(steps, bool),
                   obs_mean=np.zeros(obs), obs_var=np.ones(obs), obs_count=1.0)  # fmt: skip
    return serialize_message(trajectory_to_chunks(t, "bench", steps)[0])


def _machine_idle_seconds() -> float:
    """Idle CPU seconds of the whole machine since boot, all cores (Linux /proc/stat)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return (int(fields[4]) + int(fields[5])) / os.sysconf("SC_CLK_TCK")  # idle + iowait


def _stamps_with(argv: list[str], cfg: PPOConfig, domain: int, cpu: list, ppo_cpu: int | None) -> list[float]:
    """The learner node's publish times while the process ``argv`` subscribes to it; ``cpu`` gets
    (that process's CPU seconds, the machine's idle seconds) at each publish. ``ppo_cpu``: the core
    the learner's PPO child is pinned to (None: not pinned)."""
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = subprocess.Popen(argv, env=env)
    try:
        sample = lambda: cpu.append((cpu_seconds(proc.pid), _machine_idle_seconds()))  # noqa: E731
        # the learner starts once the subscription matched
        return node_stamps(cfg, domain, on_publish=sample, ppo_cpu=ppo_cpu)
    finally:
        proc.terminate()  # bag_record closes its bag on SIGTERM
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:  # DDS teardown hangs now and then; the bag check below tells
            print(f"warning: {argv[-1][:40]!r} still running 30 s after SIGTERM; killed", flush=True)
            proc.kill()
            proc.wait()


def _paired_round(cfg: PPOConfig, domains: tuple[int, int], bag: Path, recorded_first: bool,
                  cpus: dict[str, int] | None = None) -> dict:  # fmt: skip
    """One round: the plain and the recorded learner side by side (``cpus``: arm -> its PPO's core)."""
    argv = {"plain": [sys.executable, "-c", SUBSCRIBER],
            "recorded": [sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import record_main; record_main()",
                         "--ros-args", "-p", f"output:={bag}"]}  # fmt: skip
    stamps, cpu = {}, {"plain": [], "recorded": []}

    def arm(name: str, domain: int) -> None:
        stamps[name] = _stamps_with(argv[name], cfg, domain, cpu[name], cpus[name] if cpus else None)

    names = ["recorded", "plain"] if recorded_first else ["plain", "recorded"]
    side_by_side([lambda n=n, d=d: arm(n, d) for n, d in zip(names, domains, strict=True)])
    chunks = sum(1 for m in read_bag(bag) if m.topic == TRAJECTORY_TOPIC)
    if chunks != cfg.num_updates:
        raise RuntimeError(f"{bag}: {chunks} trajectory chunks recorded, expected {cfg.num_updates}")
    out = overlap_rates(stamps, cfg.num_envs * cfg.num_steps)
    for name, st in stamps.items():
        wall = st[-1] - st[0]
        (c0, i0), (c1, i1) = cpu[name][0], cpu[name][-1]
        out[name].update(cpu_share=(c1 - c0) / wall, machine_idle=(i1 - i0) / wall / os.cpu_count())
    return out


def settings(args: argparse.Namespace) -> tuple[PPOConfig, LearnerNodeConfig]:
    """The learners' PPO (the params file's learner section, then --learner-updates) and the learner
    node's settings (chunk_steps: the size of the chunks written)."""
    sections = read_args(args, ("learner",))
    flags = {"num_updates": args.learner_updates} if args.learner_updates is not None else {}
    return section_config(sections, "learner", PPOConfig, **flags), section_config(sections, "learner",
                                                                                   LearnerNodeConfig)  # fmt: skip


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_params_args(ap, "bench_halfcheetah_8envs.yaml")
    ap.add_argument("--chunks", type=int, default=2000, help="chunks written to and read from the bag")
    ap.add_argument("--learner-updates", type=int, default=None,
                    help="PPO updates per learner and round (default: the params file's num_updates)")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=6, help="side-by-side rounds; the median ratio is kept")
    ap.add_argument("--no-pin", action="store_true", help="do not pin each learner's PPO to its own core")
    return ap


def _bag_rates(raw: bytes, chunks: int, bag: Path) -> tuple[float, float]:
    """Seconds to write ``chunks`` copies of the serialised chunk ``raw`` to an MCAP bag and to
    read and deserialise them back."""
    t0 = time.perf_counter()
    with BagWriter(bag) as w:
        for i in range(chunks):
            w.write(TRAJECTORY_TOPIC, i, raw)
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    n = 0
    for m in read_bag(bag):
        m.decode(bag)
        n += 1
    assert n == chunks
    return write_s, time.perf_counter() - t0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    cfg, node = settings(args)
    obs_dim, act_dim = env_dims(cfg.env_id)[:2]
    placements = [dict(zip(("plain", "recorded"), c, strict=True)) if c else None
                  for c in core_pairs(args.rounds, not args.no_pin)]  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="lfl_bench_bags_"))
    try:
        # The learner first: the 660 MB of the throughput test would still be written back to
        # disk while it ran.
        domain = int(os.environ.get("ROS_DOMAIN_ID", "213"))
        rounds = []
        for r in range(args.rounds):
            rounds.append(_paired_round(cfg, (domain, domain + 1), tmp / f"recorded_{r}", recorded_first=r % 2 == 0,
                                        cpus=placements[r]))  # fmt: skip
            p, q = rounds[-1]["plain"], rounds[-1]["recorded"]
            print(f"round {r + 1}/{args.rounds}: plain {p['rate']:.0f}, recorded {q['rate']:.0f} env steps/s "
                  f"(ratio {q['rate'] / p['rate']:.3f}); recorder CPU {100 * q['cpu_share']:.1f} % of a core",
                  flush=True)  # fmt: skip
        raw = _chunk_bytes(0, node.chunk_steps, obs_dim, act_dim)
        write_s, read_s = _bag_rates(raw, args.chunks, tmp / "bag")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    plain = np.array([x["plain"]["rate"] for x in rounds])
    recorded = np.array([x["recorded"]["rate"] for x in rounds])
    mb = len(raw) / 1e6
    data = {
        "pinned_cores": placements,
        "write_mb_per_s": args.chunks * mb / write_s,
        "read_mb_per_s": args.chunks * mb / read_s,
        "steps_per_s_write": args.chunks * node.chunk_steps / write_s,
        "steps_per_s_read": args.chunks * node.chunk_steps / read_s,
        "learner_ratio_with_recording": float(np.median(recorded / plain)),
        "learner_ratio_rounds": (recorded / plain).tolist(),
        "learner_ratio_of_means": float(recorded.mean() / plain.mean()),
        "learner_steps_per_s_plain": float(plain.mean()),
        "learner_steps_per_s_recording": float(recorded.mean()),
        "recorder_cpu_share": float(np.median([x["recorded"]["cpu_share"] for x in rounds])),
        "subscriber_cpu_share": float(np.median([x["plain"]["cpu_share"] for x in rounds])),
        "machine_idle_share": float(np.median([x["recorded"]["machine_idle"] for x in rounds])),
        "learner_update_seconds": [{n: x[n]["update_seconds"] for n in x} for x in rounds],
        "learner_updates": cfg.num_updates,
        "chunk_mb": mb,
        "chunks": args.chunks,
        "chunk_steps": node.chunk_steps,
        "params_file": shown_path(args.params_file),
        "learner_ppo": asdict(cfg),
    }
    md = write_results(
        "bags", data, _page(data, rounds, cfg, args), Path(args.results_dir) if args.results_dir else None
    )
    print(md.read_text())
    return 0


def _page(data: dict, rounds: list[dict], cfg: PPOConfig, args: argparse.Namespace) -> str:
    """The markdown page of ``data`` (what main writes to bags.json) and its ``rounds``."""
    placements, ratio, mb = data["pinned_cores"], data["learner_ratio_with_recording"], data["chunk_mb"]
    plain = [x["plain"]["rate"] for x in rounds]
    recorded = [x["recorded"]["rate"] for x in rounds]
    table = markdown_table(["what", "MB/s", "env steps/s"], [
        ["write (MCAP, rosbags)", data["write_mb_per_s"], data["steps_per_s_write"]],
        ["read + deserialise", data["read_mb_per_s"], data["steps_per_s_read"]],
    ])  # fmt: skip
    where = lambda c: f"{c['plain']} / {c['recorded']}" if c else "-"  # noqa: E731
    table_rounds = markdown_table(
        ["round", "cores (plain / recorded PPO)", "plain learner", "recorded learner", "recorded / plain",
         "bag_record CPU (% of a core)"],
        [[r + 1, where(placements[r]), plain[r], recorded[r], recorded[r] / plain[r],
          100 * x["recorded"]["cpu_share"]] for r, x in enumerate(rounds)],
    )  # fmt: skip
    placement = placement_text(placements)
    head = f"{args.chunks} chunks of {data['chunk_steps']} {cfg.env_id} steps, {mb:.3f} MB each"
    return f"""# Bags: TrajectoryChunk throughput ({head})

{table}

## What recording costs the learner

Two learner nodes side by side ({cfg.env_id}, {cfg.num_envs} envs x {cfg.num_steps} steps, torch threads
{cfg.torch_threads or "default"} each: the learner of `{Path(args.params_file).name}`; {cfg.num_updates} updates, the
first one warm-up), one publishing to a plain subscriber process, the other to a `bag_record` process; {placement};
env steps/s = {cfg.num_envs * cfg.num_steps:,} / the median update time while both ran:

{table_rounds}

Ratio recorded / plain, median over {args.rounds} rounds: **{ratio:.3f}** (target >= 0.97); ratio of the means
{data["learner_ratio_of_means"]:.3f}. Every recorded bag was read back: all {cfg.num_updates} trajectories present.
CPU between the first and the last update (median over rounds): `bag_record`
{100 * data["recorder_cpu_share"]:.2f} % of one core, the plain subscriber
{100 * data["subscriber_cpu_share"]:.2f} %; the machine ({os.cpu_count()} cores) was
{100 * data["machine_idle_share"]:.0f} % idle.
"""


if __name__ == "__main__":
    raise SystemExit(main())
