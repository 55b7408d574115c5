"""Our PPO vs Stable-Baselines3 PPO, identical hyperparameters, same env, same run, alternating
rounds -> docs/results/ppo_throughput.{md,json}: the ratio (median over rounds), where our time
goes per update, and the bare env-stepping limits on one core and on two. SB3 is a bench-only
extra (requirements-bench.txt)."""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.bench.params import add_params_args, flag_help, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.core.provenance import shown_path
from lfl_nodes.core.vector_env import auto_workers, available_cores, make_sync_envs

PHASES = ("env", "policy", "reward", "gae", "update", "other")


def ours(cfg: PPOConfig) -> tuple[float, dict[str, float]]:
    """Env steps/s of the updates (rollouts and minibatch epochs; like SB3's learn(), not the
    construction of the envs and their worker processes), and the mean seconds of each phase."""
    steps, seconds, timings = 0, 0.0, []
    for u in train(cfg):
        steps = u.env_steps
        seconds += u.rollout_seconds + u.update_seconds
        timings.append(u.timings)
    return steps / seconds, {p: float(np.mean([t.get(p, 0.0) for t in timings])) for p in PHASES}


def sb3(cfg: PPOConfig) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecNormalize

    envs = VecNormalize(make_vec_env(cfg.env_id, n_envs=cfg.num_envs, seed=cfg.seed), norm_obs=True, norm_reward=False,
                        clip_obs=cfg.clip_obs, gamma=cfg.gamma)  # fmt: skip
    frac = lambda p: p  # noqa: E731  (SB3 passes the remaining progress, 1 -> 0: linear decay)
    model = PPO(
        "MlpPolicy", envs, learning_rate=lambda p: cfg.learning_rate * frac(p), n_steps=cfg.num_steps,
        batch_size=cfg.num_envs * cfg.num_steps // cfg.num_minibatches, n_epochs=cfg.update_epochs, gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda, clip_range=lambda p: cfg.clip_coef * frac(p), ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, seed=cfg.seed, device="cpu", verbose=0,
        policy_kwargs={"net_arch": {"pi": [cfg.hidden] * 2, "vf": [cfg.hidden] * 2}, "activation_fn": torch.nn.Tanh,
                       "log_std_init": 0.0},
    )  # fmt: skip
    model.set_logger(Logger(None, []))  # no empty /tmp/SB3-<date> folder per run
    total = cfg.num_updates * cfg.num_envs * cfg.num_steps
    t0 = time.perf_counter()
    model.learn(total_timesteps=total)
    envs.close()
    return total / (time.perf_counter() - t0)


def _step_envs(env_id: str, lo: int, hi: int, steps: int, barrier, out) -> None:
    """Step envs lo..hi-1 (seeds lo.., uniform random actions) and report the seconds it took."""
    envs = make_sync_envs(env_id, hi - lo)
    envs.reset(seed=list(range(lo, hi)))
    rng = np.random.default_rng(lo)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    acts = rng.uniform(low, high, (steps, hi - lo, low.shape[0])).astype(np.float32)
    if barrier is not None:
        barrier.wait()
    t0 = time.perf_counter()
    for t in range(steps):
        envs.step(acts[t])
    out.put(time.perf_counter() - t0)
    envs.close()


def env_limit(env_id: str, num_envs: int, cores: int, steps: int) -> float:
    """Bare SyncVectorEnv steps/s: ``cores`` processes each step their share of ``num_envs``
    independently (no policy, no lockstep); the rate is all steps over the slowest share's time."""
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(cores), ctx.Queue()
    bounds = np.linspace(0, num_envs, cores + 1).round().astype(int)
    procs = [ctx.Process(target=_step_envs, args=(env_id, int(lo), int(hi), steps, barrier, out))
             for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]  # fmt: skip
    for p in procs:
        p.start()
    seconds = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return num_envs * steps / max(seconds)


def ppo_config(args: argparse.Namespace) -> PPOConfig:
    """The PPO both implementations run: the params file's learner section, --env and --num-envs, for
    --updates updates with the learning rate decaying over them (as SB3's does over its learn())."""
    flags = {k: v for k, v in (("env_id", args.env), ("num_envs", args.num_envs)) if v is not None}
    return section_config(read_args(args, ("learner",)), "learner", PPOConfig, num_updates=args.updates,
                          anneal_updates=0, record_env=-1, **flags)  # fmt: skip


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__)
    add_params_args(ap, "mujoco_halfcheetah.yaml")
    ap.add_argument("--env", default=None, help=flag_help(PPOConfig, "env_id"))
    ap.add_argument("--updates", type=int, default=3,
                    help="PPO updates per implementation per round (the file's num_updates is a run's)")  # fmt: skip
    ap.add_argument(
        "--rounds", type=int, default=3, help="alternating rounds (ours, sync ours, SB3); the median is kept"
    )
    ap.add_argument("--num-envs", type=int, default=None, help=flag_help(PPOConfig, "num_envs"))
    ap.add_argument("--limit-steps", type=int, default=2048, help="steps per env for the bare env-stepping limits")
    return ap


def _rounds(cfg: PPOConfig, n: int) -> tuple[list[dict], list[dict]]:
    """``n`` alternating rounds of ours, ours on one core's envs and SB3: their rates and our breakdowns."""
    threads = torch.get_num_threads()
    rounds, breakdowns = [], []
    t_start = time.monotonic()
    for r in range(n):
        a, bd = ours(cfg)
        torch.set_num_threads(threads)
        a1, _ = ours(replace(cfg, env_workers=1))
        torch.set_num_threads(threads)
        b = sb3(cfg)
        torch.set_num_threads(threads)
        rounds.append({"ours_steps_per_s": a, "ours_sync_env_steps_per_s": a1, "sb3_steps_per_s": b, "ratio": a / b})
        breakdowns.append(bd)
        done = r + 1
        eta = (n - done) * (time.monotonic() - t_start) / done
        print(f"round {done}/{n}: ours {a:.0f}, ours on one core's envs {a1:.0f}, SB3 {b:.0f} steps/s, "
              f"ratio {a / b:.2f}  (ETA {eta:.0f} s)", flush=True)  # fmt: skip
    return rounds, breakdowns


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    cfg = ppo_config(args)
    args.env = cfg.env_id
    threads = torch.get_num_threads()
    steps_per_update = cfg.num_envs * cfg.num_steps
    print(f"{args.rounds} rounds of {args.updates} updates of {cfg.num_envs} x {cfg.num_steps} steps on {args.env}",
          flush=True)  # fmt: skip
    rounds, breakdowns = _rounds(cfg, args.rounds)
    med = lambda key: statistics.median(x[key] for x in rounds)  # noqa: E731
    breakdown = {p: statistics.median(bd[p] for bd in breakdowns) for p in PHASES}
    print("bare env stepping ...", flush=True)
    lim1 = env_limit(args.env, cfg.num_envs, 1, args.limit_steps)
    lim2 = env_limit(args.env, cfg.num_envs, 2, args.limit_steps) if available_cores() >= 2 else float("nan")
    # What two cores allow: env stepping at the two-core limit plus everything else at our measured cost.
    rest = sum(v for p, v in breakdown.items() if p != "env")
    bound = steps_per_update / (steps_per_update / lim2 + rest)
    a = med("ours_steps_per_s")
    hp = {k: v for k, v in asdict(cfg).items() if k not in ("record_env", "torch_threads")}
    data = {"env": args.env, "ours_steps_per_s": a, "sb3_steps_per_s": med("sb3_steps_per_s"), "ratio": med("ratio"),
            "rounds": rounds, "breakdown": breakdown, "env_limit_1core": lim1, "env_limit_2core": lim2,
            "two_core_bound": bound, "ours_vs_bound": a / bound, "hyperparameters": hp,
            "torch_threads_default": threads, "updates_per_round": args.updates,
            "params_file": shown_path(args.params_file)}  # fmt: skip
    md = write_results("ppo_throughput", data, _page(data, cfg, args),
                       Path(args.results_dir) if args.results_dir else None)  # fmt: skip
    print(md.read_text())
    return 0


def _page(data: dict, cfg: PPOConfig, args: argparse.Namespace) -> str:
    """The markdown page of ``data`` (what main writes to ppo_throughput.json)."""
    import stable_baselines3

    breakdown, rounds, threads = data["breakdown"], data["rounds"], data["torch_threads_default"]
    ratio, a, b, bound = data["ratio"], data["ours_steps_per_s"], data["sb3_steps_per_s"], data["two_core_bound"]
    total = sum(breakdown.values())
    bd_rows = [[p, breakdown[p], f"{100 * breakdown[p] / total:.0f} %"] for p in PHASES]
    round_rows = [[i + 1, x["ours_steps_per_s"], x["ours_sync_env_steps_per_s"], x["sb3_steps_per_s"], x["ratio"]]
                  for i, x in enumerate(rounds)]  # fmt: skip
    workers = cfg.env_workers or auto_workers(cfg.num_envs)
    return f"""# PPO throughput: ours vs Stable-Baselines3 {stable_baselines3.__version__}

Same env ({args.env}), same hyperparameters (`{Path(args.params_file).name}`'s learner: {cfg.num_envs} envs
x {cfg.num_steps} steps, {cfg.update_epochs} epochs, {cfg.num_minibatches} minibatches,
{cfg.hidden}-{cfg.hidden} tanh, observation normalisation), same machine, same run, {args.updates} updates
each per round, rounds alternating. Env steps per second of the
training loop, rollouts and updates included (SB3: `learn()`; ours: the updates' rollout and update seconds),
construction of envs and worker processes excluded in both. Ours steps the envs in {workers} worker processes
(`PPOConfig.env_workers`); "one core's envs" is ours with one in-process SyncVectorEnv (`env_workers=1`).
SB3 runs its own defaults otherwise (DummyVecEnv, torch threads {threads}).

{markdown_table(["round", "ours", "ours, one core's envs", "SB3", "ours / SB3"], round_rows)}

Ratio ours / SB3 (median of {args.rounds} rounds): **{ratio:.2f}** (ours {a:.0f}, SB3 {b:.0f} env steps/s).

## Where our time goes (seconds per update of {cfg.num_envs * cfg.num_steps} steps, median over rounds)

{markdown_table(["phase", "seconds", "share"], bd_rows)}

env: the vector env's step; policy: the rollout's forward and sampling; reward: a learned reward_fn
(none here); gae: the value passes and GAE; update: {cfg.update_epochs} x {cfg.num_minibatches} minibatch steps.

## Limits of this machine ({available_cores()} cores)

{
        markdown_table(
            ["bare vector env, random actions", "env steps/s"],
            [
                ["one core (SyncVectorEnv, all envs)", data["env_limit_1core"]],
                ["two cores (two processes, half the envs each, no lockstep)", data["env_limit_2core"]],
            ],
        )
    }

Two-core bound for our PPO (env stepping at the two-core limit, every other phase at its measured
cost): {bound:.0f} env steps/s; ours reaches {100 * a / bound:.0f} % of it. The update phase runs the
actor's forward and backward on one core and the critic's on the other (one torch thread each:
two intra-op threads were slower on 2048-row minibatches here).
"""


if __name__ == "__main__":
    raise SystemExit(main())
