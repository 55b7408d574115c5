"""What publishing costs the learner: core PPO alone vs the learner node publishing every policy's
trajectory (TrajectoryChunk) and LearnerProgress to a subscriber in another process
-> docs/results/ros_overhead.{md,json}. Both run the params file's learner (by default
lfl_nodes/config/bench_halfcheetah_8envs.yaml: HalfCheetah-v5, 8 envs, one torch thread).

The two arms run side by side (one torch thread each, each PPO in its own process), so both see the
same machine: run one after the other, arms drifted by +-20 % from minute to minute on this VM,
far more than the 3 % in question (bench_bags measured that). Which arm starts first alternates.
Each rate is an update's env steps over the median update time inside the window where both ran.
Unpinned, two side-by-side runs disagreed by 20 % (0.935 and 1.129): something lasting a whole run
favoured one arm. So each arm's PPO process is pinned to its own core, and the cores swap every
round (``--no-pin`` turns this off).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from lfl_nodes.bench.params import add_params_args, flag_help, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.core.provenance import shown_path
from lfl_nodes.nodes.common import apply_network_rule, overrides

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


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process, its children excluded (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pin(pid: int, cpu: int) -> None:
    """Pin every thread of a process to one core (threads started later inherit their creator's)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except ProcessLookupError:  # the thread ended meanwhile
            pass


def core_pairs(rounds: int, enabled: bool) -> list[tuple[int, int] | None]:
    """Per round, the two cores the arms' PPO processes get, swapped every round; None: not pinned
    (``enabled`` false, or fewer than 2 cores allowed)."""
    allowed = sorted(os.sched_getaffinity(0))
    if not enabled or len(allowed) < 2:
        return [None] * rounds
    return [(allowed[r % 2], allowed[(r + 1) % 2]) for r in range(rounds)]


def placement_text(pairs: list) -> str:
    return "each arm's PPO process pinned to its own core, the cores swapped every round" if pairs[0] else \
        "placement left to the scheduler"  # fmt: skip


def core_stamps(cfg: PPOConfig) -> list[float]:
    """perf_counter at the end of every PPO update of the core learner."""
    return [time.perf_counter() for _ in train(cfg)]


def _core_worker(cfg: PPOConfig, out, cpu: int | None) -> None:
    if cpu is not None:
        pin(os.getpid(), cpu)
    out.put(core_stamps(cfg))  # perf_counter is CLOCK_MONOTONIC: comparable across processes


def overlap_rates(stamps: dict[str, list[float]], steps_per_update: int) -> dict[str, dict]:
    """Per arm: env steps/s over the median update time inside the window where every arm ran."""
    lo, hi = max(s[0] for s in stamps.values()), min(s[-1] for s in stamps.values())
    out = {}
    for name, st in stamps.items():
        dt = [b - a for a, b in zip(st[:-1], st[1:], strict=True) if a >= lo and b <= hi]
        if not dt:
            raise RuntimeError("the arms did not overlap for a whole update; use more updates")
        out[name] = {"rate": steps_per_update / float(np.median(dt)), "update_seconds": dt}
    return out


def node_stamps(cfg: PPOConfig, domain_id: int, on_publish=None, ppo_cpu: int | None = None) -> list[float]:
    """perf_counter at every policy the learner node publishes (one per update); ``on_publish()``
    runs right after each. ``ppo_cpu``: pin the node's PPO child to that core."""
    from lfl_nodes.nodes.learner import LearnerNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    # every PPO field: the node arm runs exactly the core arm's PPO
    node = LearnerNode(context=ctx, parameter_overrides=overrides(exit_when_done=True, **asdict(cfg)))
    stamps = []
    publish = node._publish

    def timed(step):  # wrap the node's publish to time each policy's hand-over
        publish(step)
        stamps.append(time.perf_counter())
        if ppo_cpu is not None:
            pin(node.backend.proc.pid, ppo_cpu)  # again: catches threads the child started since
        if on_publish is not None:
            on_publish()

    node._publish = timed
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)

    def spin():
        pinned = ppo_cpu is None
        while not node.done:
            ex.spin_once(timeout_sec=0.05)
            if not pinned and node.backend.proc.pid is not None:
                pin(node.backend.proc.pid, ppo_cpu)
                pinned = True

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    th.join()
    ex.shutdown()
    node.close()
    node.destroy_node()
    ctx.try_shutdown()
    return stamps


def side_by_side(arms) -> None:
    """Run the callables at the same time, each in a thread; re-raise the first error here."""
    errors = []

    def run(arm) -> None:
        try:
            arm()
        except BaseException as e:  # surfaced below, on the calling thread
            errors.append(e)

    threads = [threading.Thread(target=run, args=(a,)) for a in arms]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def paired_round(cfg: PPOConfig, domain: int, core_first: bool, subscriber_pid: int,
                 cpus: tuple[int, int] | None = None) -> dict:  # fmt: skip
    """Core PPO (spawned process) and the learner node (its PPO in its own child) side by side.
    Also the CPU shares, while the node ran, of this process (the node itself, its DDS threads)
    and of the subscriber: what the node arm adds to the machine besides its PPO.
    cpus: (core arm's core, node arm's PPO core), or None to leave placement to the scheduler."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    stamps, cpu = {}, []

    def core() -> None:
        p = ctx.Process(target=_core_worker, args=(cfg, q, cpus[0] if cpus else None))
        p.start()
        while "core" not in stamps:
            try:
                stamps["core"] = q.get(timeout=1.0)
            except queue.Empty:
                if not p.is_alive():
                    raise RuntimeError(f"the core PPO process exited with {p.exitcode}") from None
        p.join()

    def ros() -> None:
        sample = lambda: cpu.append((cpu_seconds(os.getpid()), cpu_seconds(subscriber_pid)))  # noqa: E731
        stamps["ros"] = node_stamps(cfg, domain, on_publish=sample, ppo_cpu=cpus[1] if cpus else None)

    side_by_side([core, ros] if core_first else [ros, core])
    out = overlap_rates(stamps, cfg.num_envs * cfg.num_steps)
    wall = stamps["ros"][-1] - stamps["ros"][0]
    out["ros"]["node_cpu_share"] = (cpu[-1][0] - cpu[0][0]) / wall
    out["ros"]["subscriber_cpu_share"] = (cpu[-1][1] - cpu[0][1]) / wall
    return out


def learner_config(args: argparse.Namespace) -> PPOConfig:
    """Both arms' PPO: the params file's learner section, then --env and --updates."""
    flags = {k: v for k, v in (("env_id", args.env), ("num_updates", args.updates)) if v is not None}
    return section_config(read_args(args, ("learner",)), "learner", PPOConfig, **flags)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_params_args(ap, "bench_halfcheetah_8envs.yaml")
    ap.add_argument("--env", default=None, help=flag_help(PPOConfig, "env_id"))
    ap.add_argument("--updates", type=int, default=None, help="PPO updates per arm and round (default: the params "
                                                              "file's num_updates)")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=6, help="side-by-side rounds; the median ratio is kept")
    ap.add_argument("--no-pin", action="store_true", help="do not pin each arm's PPO to its own core")
    return ap


def _rounds(args, cfg, domain: int, placements: list) -> list[dict]:
    """The paired rounds, beside one subscriber process that lives through all of them."""
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], stdout=subprocess.PIPE, text=True,
                           env={**os.environ, "ROS_DOMAIN_ID": str(domain)})  # fmt: skip
    assert sub.stdout.readline().strip() == "READY"
    rounds = []
    try:
        for r in range(args.rounds):
            rounds.append(paired_round(cfg, domain, core_first=r % 2 == 0, subscriber_pid=sub.pid,
                                       cpus=placements[r]))  # fmt: skip
            c, n = rounds[-1]["core"]["rate"], rounds[-1]["ros"]["rate"]
            print(f"round {r + 1}/{args.rounds}: core {c:.0f}, node {n:.0f} env steps/s (ratio {n / c:.3f})",
                  flush=True)  # fmt: skip
    finally:
        sub.terminate()
        try:
            sub.wait(timeout=30)
        except subprocess.TimeoutExpired:  # a plain rclpy subscriber sometimes ignores SIGTERM here
            sub.kill()
            sub.wait()
    return rounds


def _report(args, cfg, rounds: list[dict], placements: list) -> Path:
    """ros_overhead.{md,json}; returns the markdown's path."""
    core = np.array([x["core"]["rate"] for x in rounds])
    ros = np.array([x["ros"]["rate"] for x in rounds])
    ratio = float(np.median(ros / core))
    node_cpu = float(np.median([x["ros"]["node_cpu_share"] for x in rounds]))
    sub_cpu = float(np.median([x["ros"]["subscriber_cpu_share"] for x in rounds]))
    data = {"core_steps_per_s": float(core.mean()), "with_ros_steps_per_s": float(ros.mean()), "ratio": ratio,
            "ratio_rounds": (ros / core).tolist(), "ratio_of_means": float(ros.mean() / core.mean()),
            "update_seconds": [{k: x[k]["update_seconds"] for k in x} for x in rounds], "env": cfg.env_id,
            "updates_per_arm": cfg.num_updates, "rounds": args.rounds, "node_process_cpu_share": node_cpu,
            "subscriber_cpu_share": sub_cpu, "pinned_cores": placements,
            "params_file": shown_path(args.params_file), "learner_ppo": asdict(cfg)}  # fmt: skip
    where = lambda c: f"{c[0]} / {c[1]}" if c else "-"  # noqa: E731
    table = markdown_table(["round", "cores (core / node PPO)", "core PPO alone", "learner node, publishing",
                            "node / core"],
                           [[r + 1, where(placements[r]), core[r], ros[r], ros[r] / core[r]]
                            for r in range(args.rounds)])  # fmt: skip
    placement = placement_text(placements)
    body = f"""# ROS overhead: the learner with and without publishing

Core PPO ({cfg.env_id}, {cfg.num_envs} envs x {cfg.num_steps} steps, torch threads {cfg.torch_threads or "default"}:
the learner of `{Path(args.params_file).name}`) in its own process, and side by side with it the same
PPO in the learner node publishing each policy's {cfg.num_steps}-step trajectory and LearnerProgress to a
subscriber in another process; {args.rounds} rounds of {cfg.num_updates} updates, the arm that starts
first alternating, {placement}; env steps/s = {cfg.num_envs * cfg.num_steps:,} / the median update
time while both ran:

{table}

Ratio node / core, median over {args.rounds} rounds: **{ratio:.3f}** (target >= 0.97); ratio of the means
{data["ratio_of_means"]:.3f}. Besides its PPO child, the node arm runs the node's own process
({100 * node_cpu:.1f} % of one core while it ran, median over rounds: executor, DDS threads, the
hand-over from the child) and the subscriber ({100 * sub_cpu:.1f} %). Both arms saturate the
{os.cpu_count()} cores, so that CPU comes out of the same machine the two PPO processes share. (Earlier
versions of this bench ran the arms one after the other and reported 1.01; their arms drifted by
more than the margin from minute to minute. Side by side but unpinned, two runs gave 0.935 and
1.129.)
"""
    md = write_results("ros_overhead", data, body, Path(args.results_dir) if args.results_dir else None)
    return md


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    apply_network_rule()  # localhost discovery, the project's DDS profile
    placements = core_pairs(args.rounds, not args.no_pin)
    domain = int(os.environ.get("ROS_DOMAIN_ID", "212"))
    cfg = learner_config(args)
    rounds = _rounds(args, cfg, domain, placements)
    print(_report(args, cfg, rounds, placements).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
