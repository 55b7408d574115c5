"""The observer's memory while policies arrive -> docs/results/observer_memory.{md,json}.

A live ObserverNode (in this process, its chunk handler called with each message as the
subscription would: conversion, validation, buffer, store) receives 10 x ``window`` policies, each
on ``envs`` envs of random steps the size of the params file's (by default HalfCheetah's: 2048 steps
x 17 obs x 6 actions), with fits off so that only what the node keeps is measured. The process's
RSS is read after each policy, with ``window`` W (only the last W policies in memory) and with 0
(every policy kept) as the control.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context

from lfl_nodes.bench.params import add_params_args, flag_help, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.provenance import shown_path
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.vector_env import env_dims
from lfl_nodes.nodes.common import overrides
from lfl_nodes.nodes.conversions import trajectory_to_chunks
from lfl_nodes.nodes.observer import ObserverNode, ObserverNodeConfig


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


@dataclass(frozen=True)
class Sizes:
    """What one env of a policy sends: ``steps`` steps of ``obs``-sized observations and ``act``-sized actions."""

    env_id: str
    steps: int
    obs: int
    act: int


def policy(k: int, env: int, rng: np.random.Generator, size: Sizes) -> Trajectory:
    obs = rng.standard_normal((size.steps + 1, size.obs)).astype(np.float32)
    done = np.zeros(size.steps, bool)
    act = rng.standard_normal((size.steps, size.act)).astype(np.float32)
    return Trajectory(obs[:-1], obs[1:], act, done, done.copy(), k, env, obs_mean=np.zeros(size.obs, np.float32),
                      obs_var=np.ones(size.obs, np.float32), obs_count=1.0)  # fmt: skip


def run(window: int, policies: int, envs: int, out_dir: Path, chunk_steps: int, size: Sizes) -> list[float]:
    """RSS (MB) after each of ``policies`` policies reaches an observer keeping ``window``."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = ObserverNode(context=ctx, parameter_overrides=overrides(
            env_id=size.env_id, output_dir=str(out_dir), window=window, fit_every=0))  # fmt: skip
        rng = np.random.default_rng(0)
        out = []
        for k in range(policies):
            for e in range(envs):
                for msg in trajectory_to_chunks(policy(k, e, rng, size), "memory-bench", chunk_steps):
                    node.on_chunk(msg)
            out.append(rss_mb())
        assert node.buffer.complete_policies() == list(range(policies)), "a chunk was refused"
        node.close()
        node.destroy_node()
        return out
    finally:
        rclpy.shutdown(context=ctx)


def settings(args: argparse.Namespace) -> tuple[Sizes, int]:
    """(what each env of a policy sends, the observer's window): the params file's learner (env_id,
    num_steps) and observer (window) sections, then --window."""
    sections = read_args(args, ("learner", "observer"))
    learner = section_config(sections, "learner", PPOConfig)
    window = section_config(sections, "observer", ObserverNodeConfig).window if args.window is None else args.window
    if window < 1:
        raise SystemExit("error: the window must be >= 1 (0 keeps every policy: the control, run anyway)")
    return Sizes(learner.env_id, learner.num_steps, *env_dims(learner.env_id)[:2]), window


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_params_args(ap, "mujoco_halfcheetah.yaml")
    ap.add_argument("--window", type=int, default=None, help=flag_help(ObserverNodeConfig, "window"))
    ap.add_argument("--times", type=int, default=10, help="policies sent = times x window")
    ap.add_argument("--envs", type=int, default=8, help="envs per policy (the learner has num_envs)")
    ap.add_argument("--chunk-steps", type=int, default=512,
                    help="steps per chunk sent (the learner's chunk_steps is 2048; smaller, so that each policy "
                         "arrives in several chunks)")  # fmt: skip
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    size, window = settings(args)
    n = window * args.times
    # obs, next_obs, actions (+ flags) as float32
    per_policy_mb = args.envs * size.steps * (2 * size.obs + size.act + 2) * 4 / 2**20
    curves = {}
    for w in (window, 0):  # the bound first: the control's growth must not be in its baseline
        with tempfile.TemporaryDirectory() as tmp:
            curves[w] = run(w, n, args.envs, Path(tmp), args.chunk_steps, size)
            print(f"window {w}: RSS {curves[w][0]:.0f} MB after 1 policy, {curves[w][-1]:.0f} MB after {n}")
    rows, marks, slopes = [], sorted({window, *range(window, n + 1, window)}), {}
    for w, c in curves.items():
        slopes[str(w)] = float(np.polyfit(np.arange(window, n + 1), c[window - 1 :], 1)[0])  # after W
        rows.append([w or "0 (all kept)", *[f"{c[m - 1]:.0f}" for m in marks], f"{slopes[str(w)]:.3f}"])
    data = {"env": size.env_id, "steps_per_policy": size.steps, "envs_per_policy": args.envs, "window": window,
            "policies": n,
            "data_mb_per_policy": per_policy_mb, "rss_mb": {str(w): c for w, c in curves.items()},
            "slope_mb_per_policy_after_window": slopes, "chunk_steps": args.chunk_steps,
            "params_file": shown_path(args.params_file)}  # fmt: skip
    md = (f"# Observer memory while {n} policies arrive (window {window})\n\n"
          f"`scripts/bench_observer_memory`. {__doc__.split(chr(10), 2)[2].strip()}\n\n"
          f"Each policy is {args.envs} x {size.steps} steps, {per_policy_mb:.2f} MB of float32 data. RSS in MB after "
          "that many policies; the last column is the least-squares growth per policy after the first W.\n\n"
          + markdown_table(["window", *[f"after {m}" for m in marks], "MB / policy after W"], rows) + "\n")  # fmt: skip
    out = Path(args.results_dir) if args.results_dir else None
    print(write_results("observer_memory", data, md, out).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
