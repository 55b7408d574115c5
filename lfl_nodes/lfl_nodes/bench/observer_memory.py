"""The observer's memory while policies arrive -> docs/results/observer_memory.{md,json}.

A live ObserverNode (in this process, its chunk handler called with each message as the
subscription would: conversion, validation, buffer, store) receives 10 x ``window`` policies, each
on ``envs`` envs of HalfCheetah-sized chunks (2048 steps x 17 obs x 6 actions, random values), with fits off so
that only what the node keeps is measured. The process's RSS is read after each policy, with
``window`` W (only the last W policies in memory) and with 0 (every policy kept) as the control.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.nodes.common import overrides
from lfl_nodes.nodes.conversions import trajectory_to_chunks
from lfl_nodes.nodes.observer import ObserverNode

ENV, OBS, ACT, STEPS = "HalfCheetah-v5", 17, 6, 2048


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def policy(k: int, env: int, rng: np.random.Generator) -> Trajectory:
    obs = rng.standard_normal((STEPS + 1, OBS)).astype(np.float32)
    done = np.zeros(STEPS, bool)
    act = rng.standard_normal((STEPS, ACT)).astype(np.float32)
    return Trajectory(obs[:-1], obs[1:], act, done, done.copy(), k, env,
                      obs_mean=np.zeros(OBS, np.float32), obs_var=np.ones(OBS, np.float32), obs_count=1.0)  # fmt: skip


def run(window: int, policies: int, envs: int, out_dir: Path, chunk_steps: int) -> list[float]:
    """RSS (MB) after each of ``policies`` policies reaches an observer keeping ``window``."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = ObserverNode(context=ctx, parameter_overrides=overrides(
            env_id=ENV, output_dir=str(out_dir), window=window, fit_every=0))  # fmt: skip
        rng = np.random.default_rng(0)
        out = []
        for k in range(policies):
            for e in range(envs):
                for msg in trajectory_to_chunks(policy(k, e, rng), "memory-bench", chunk_steps):
                    node.on_chunk(msg)
            out.append(rss_mb())
        assert node.buffer.complete_policies() == list(range(policies)), "a chunk was refused"
        node.close()
        node.destroy_node()
        return out
    finally:
        rclpy.shutdown(context=ctx)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--window", type=int, default=11, help="the observer's window (HalfCheetah's params file: 11)")
    ap.add_argument("--times", type=int, default=10, help="policies sent = times x window")
    ap.add_argument("--envs", type=int, default=8, help="envs per policy (the learner has 32)")
    ap.add_argument("--chunk-steps", type=int, default=512)
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    n = args.window * args.times
    per_policy_mb = args.envs * STEPS * (2 * OBS + ACT + 2) * 4 / 2**20  # obs, next_obs, actions (+ flags) as float32
    curves = {}
    for w in (args.window, 0):  # the bound first: the control's growth must not be in its baseline
        with tempfile.TemporaryDirectory() as tmp:
            curves[w] = run(w, n, args.envs, Path(tmp), args.chunk_steps)
            print(f"window {w}: RSS {curves[w][0]:.0f} MB after 1 policy, {curves[w][-1]:.0f} MB after {n}")
    rows, marks, slopes = [], sorted({args.window, *range(args.window, n + 1, args.window)}), {}
    for w, c in curves.items():
        slopes[str(w)] = float(np.polyfit(np.arange(args.window, n + 1), c[args.window - 1 :], 1)[0])  # after W
        rows.append([w or "0 (all kept)", *[f"{c[m - 1]:.0f}" for m in marks], f"{slopes[str(w)]:.3f}"])
    data = {"env": ENV, "steps_per_policy": STEPS, "envs_per_policy": args.envs, "window": args.window, "policies": n,
            "data_mb_per_policy": per_policy_mb, "rss_mb": {str(w): c for w, c in curves.items()},
            "slope_mb_per_policy_after_window": slopes}  # fmt: skip
    md = (f"# Observer memory while {n} policies arrive (window {args.window})\n\n"
          f"`scripts/bench_observer_memory`. {__doc__.split(chr(10), 2)[2].strip()}\n\n"
          f"Each policy is {args.envs} x {STEPS} steps, {per_policy_mb:.2f} MB of float32 data. RSS in MB after "
          "that many policies; the last column is the least-squares growth per policy after the first W.\n\n"
          + markdown_table(["window", *[f"after {m}" for m in marks], "MB / policy after W"], rows) + "\n")  # fmt: skip
    out = Path(args.results_dir) if args.results_dir else None
    print(write_results("observer_memory", data, md, out).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
