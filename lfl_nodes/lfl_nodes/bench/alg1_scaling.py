"""Algorithm 1's fit time and peak memory over the observed data: K + 1 in (6, 11, 21) observed
policies x pairs per policy in (2,048, 8,192, 32,768, 65,536 = all 32 envs of the learner)
-> docs/results/alg1_scaling.{md,json}.

The data is real: one HalfCheetah PPO learner at the paper's settings records every env of its
first ``max(policies)`` policies (``PPOConfig.publish_envs=all``); a fit on P policies x E envs uses
the last P policies and envs 0..E-1 of each. Each fit runs in a fresh process, which reports its
own peak RSS. The learner and Algorithm 1 run with the params file's settings (``--params-file``,
by default the HalfCheetah one) and its ``batch_pairs`` (2,048: the paper's full batch at its size, sampled beyond it).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.bench.experiment import experiment_from_params
from lfl_nodes.bench.results import markdown_table, repo_root, write_results
from lfl_nodes.core.algorithm1 import Algorithm1Config, fit_reward
from lfl_nodes.core.metrics import eta_s
from lfl_nodes.core.ppo import PPOConfig, resolve_device, train
from lfl_nodes.core.trajectory import Trajectory

PHASES = ("policies", "divergences", "reward_init", "consistency")
FIELDS = ("observations", "next_observations", "actions", "terminated", "truncated")


def record(learner: PPOConfig, policies: int, path: Path) -> None:
    """Run the learner for ``policies`` updates, saving every env's steps of each policy."""
    cfg = replace(
        learner, num_updates=policies, anneal_updates=max(learner.anneal_updates, policies), publish_envs="all"
    )
    arrays = {}
    t0 = time.monotonic()
    for u in train(cfg):
        for t in u.trajectories:
            for f in FIELDS:
                arrays[f"{u.policy_index}/{t.env_index}/{f}"] = getattr(t, f)
        t0_ = u.trajectories[0]
        arrays[f"{u.policy_index}/stats"] = np.concatenate([t0_.obs_mean, t0_.obs_var, [t0_.obs_count]])
        done = u.policy_index + 1
        eta = eta_s(done, policies, time.monotonic() - t0)
        print(f"  learner policy {done}/{policies}: {u.steps_per_second:.0f} steps/s, ETA {eta:.0f} s", flush=True)
    np.savez(path, **arrays)


def _load(path: str, first: int, last: int, envs: int) -> list[Trajectory]:
    z = np.load(path)
    out = []
    for k in range(first, last):
        stats = z[f"{k}/stats"]
        d = (stats.shape[0] - 1) // 2
        parts = [Trajectory(*(z[f"{k}/{e}/{f}"] for f in FIELDS), policy_index=k, env_index=e, obs_mean=stats[:d],
                            obs_var=stats[d:2 * d], obs_count=float(stats[-1])) for e in range(envs)]  # fmt: skip
        out.append(Trajectory.concatenate(parts))
    return out


def _fit(path: str, first: int, last: int, envs: int, cfg: Algorithm1Config, out) -> None:
    trajs = _load(path, first, last, envs)
    t0 = time.perf_counter()
    model = fit_reward(trajs, cfg)
    seconds = time.perf_counter() - t0
    out.put({"seconds": seconds, "phases": model.seconds,
             "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})  # fmt: skip


def _measure(path: Path, policies: list[int], envs: list[int], steps: int, cfg: Algorithm1Config, device: str
             ) -> list[dict]:  # fmt: skip
    """One fit per (policies, envs) cell, each in a fresh process that reports its own peak RSS;
    ``steps``: each env's pairs per policy."""
    ctx = mp.get_context("spawn")
    grid = [(p, e) for p in policies for e in envs]
    rows = []
    t0 = time.monotonic()
    for i, (p, e) in enumerate(grid):
        out = ctx.Queue()
        proc = ctx.Process(target=_fit, args=(str(path), max(policies) - p, max(policies), e, cfg, out))
        proc.start()
        r = out.get()
        proc.join()
        pairs = e * steps
        rows.append({"policies": p, "pairs_per_policy": pairs, "seconds": r["seconds"],
                     "peak_rss_mb": r["peak_rss_mb"], "device": device, "phases": r["phases"]})  # fmt: skip
        eta = eta_s(i + 1, len(grid), time.monotonic() - t0)
        print(f"  {p:2d} policies x {pairs:6d} pairs: {r['seconds']:6.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB "
              f"(fit {i + 1}/{len(grid)}, ETA {eta:.0f} s)", flush=True)  # fmt: skip
    return rows


def _body(args, rows: list[dict], cfg: Algorithm1Config, device: str, policies: list[int]) -> str:
    paper = next((r for r in rows if r["policies"] == 11 and r["pairs_per_policy"] == 2048), None)
    paper = f"Paper size (11 policies x 2,048 pairs): **{paper['seconds']:.1f} s** (target <= 20 s).\n" if paper else ""
    table = markdown_table(
        ["policies (K + 1)", "pairs per policy", "seconds", "of which: policies / KL / reward init / consistency",
         "peak RSS (MB)"],
        [[r["policies"], r["pairs_per_policy"], r["seconds"],
          " / ".join(f"{r['phases'].get(k, 0.0):.1f}" for k in PHASES),
          r["peak_rss_mb"]] for r in rows],
    )  # fmt: skip
    gpu = "" if device != "cpu" or torch.cuda.is_available() else "No GPU was available for this table.\n"
    return f"""# Algorithm 1: fit time and peak memory over the observed data

{args.env} learner of `{Path(args.params_file).name}` (seed {args.seed}), every env of its first {max(policies)}
policies recorded; each fit on the last K + 1 policies and the first pairs/{args.steps} envs of each, in a fresh process
({device}, torch's default threads; peak RSS is host memory). Algorithm 1 with that file's settings ({cfg.policy_model}
policy model, {cfg.policy_steps} policy and {cfg.consistency_steps} consistency steps), `batch_pairs` {cfg.batch_pairs}:
full batches at the paper's size, {cfg.batch_pairs} pairs per policy sampled per step beyond it, so the steps
cost the same and only the held-out checks, the KL pass and the data grow.

{table}

{paper}{gpu}"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params-file", default=str(repo_root() / "lfl_nodes" / "config" / "mujoco_halfcheetah.yaml"),
                    help="the learner and Algorithm 1 settings (the nodes' params file)")  # fmt: skip
    ap.add_argument("--policies", default="6,11,21", help="observed policies per fit (K + 1)")
    ap.add_argument("--envs", default="1,4,16,32", help="learner envs per policy (x its num_steps pairs each: 2,048)")
    ap.add_argument("--seed", type=int, default=0, help="the learner's seed; every seed of the file shifts with it")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                    help="where Algorithm 1 runs (default: the params file's observer.neural_device)")  # fmt: skip
    ap.add_argument("--results-dir", default="", help="where alg1_scaling.{md,json} go (default docs/results)")
    args = ap.parse_args(argv)
    policies = [int(x) for x in args.policies.split(",")]
    envs = [int(x) for x in args.envs.split(",")]
    exp = experiment_from_params(args.params_file, args.seed)
    cfg, args.env, args.steps = exp.algorithm1, exp.learner.env_id, exp.learner.num_steps
    cfg = replace(cfg, device=args.device) if args.device else cfg
    device = str(resolve_device(cfg.device))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "steps.npz"
        print(f"recording {max(policies)} policies x {max(envs)} envs of a {args.env} learner ...", flush=True)
        record(exp.learner, max(policies), path)
        rows = _measure(path, policies, envs, args.steps, cfg, device)
    data = {"env": args.env, "seed": args.seed, "batch_pairs": cfg.batch_pairs, "rows": rows,
            "torch_threads": torch.get_num_threads()}  # fmt: skip
    md = write_results("alg1_scaling", data, _body(args, rows, cfg, device, policies),
                       Path(args.results_dir) if args.results_dir else None)  # fmt: skip
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
