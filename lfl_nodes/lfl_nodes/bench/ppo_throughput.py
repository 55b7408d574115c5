"""Our PPO vs Stable-Baselines3 PPO, identical hyperparameters, same env, same run
-> docs/results/ppo_throughput.{md,json}. SB3 is a bench-only extra (requirements-bench.txt)."""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict

import torch

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.ppo import PPOConfig, train


def ours(cfg: PPOConfig) -> float:
    t0 = time.perf_counter()
    steps = 0
    for u in train(cfg):
        steps = u.env_steps
    return steps / (time.perf_counter() - t0)


def sb3(cfg: PPOConfig) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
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
    total = cfg.num_updates * cfg.num_envs * cfg.num_steps
    t0 = time.perf_counter()
    model.learn(total_timesteps=total)
    return total / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--env", default="HalfCheetah-v5")
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    cfg = PPOConfig(env_id=args.env, num_envs=args.num_envs, num_updates=args.updates, record_env=-1)
    threads = torch.get_num_threads()
    print(f"ours: {args.updates} updates of {cfg.num_envs} x {cfg.num_steps} steps on {args.env} ...", flush=True)
    a = ours(cfg)
    torch.set_num_threads(threads)
    print(f"  {a:.0f} env steps/s\nstable-baselines3: the same ...", flush=True)
    b = sb3(cfg)
    print(f"  {b:.0f} env steps/s", flush=True)
    hp = {k: v for k, v in asdict(cfg).items() if k not in ("record_env", "torch_threads")}
    data = {"env": args.env, "ours_steps_per_s": a, "sb3_steps_per_s": b, "ratio": a / b, "hyperparameters": hp,
            "torch_threads": threads}  # fmt: skip
    import stable_baselines3

    body = f"""# PPO throughput: ours vs Stable-Baselines3 {stable_baselines3.__version__}

Same env ({args.env}), same hyperparameters (the paper's: {cfg.num_envs} envs x {cfg.num_steps} steps,
{cfg.update_epochs} epochs, {cfg.num_minibatches} minibatches, 64-64 tanh, observation normalisation), same
machine, same run, {args.updates} updates each, torch threads {threads}. Env steps per second including updates.

{markdown_table(["implementation", "env steps/s"], [["lfl core PPO", a], ["Stable-Baselines3 PPO", b]])}

Ratio ours / SB3: **{a / b:.2f}**.
"""
    from pathlib import Path

    md = write_results("ppo_throughput", data, body, Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
