"""Table 3 (paper sec. 6.2) on MuJoCo -> docs/results/mujoco_<env>.{md,json}.

--size paper: the paper's PPO (32 envs x 2048 steps, 10 epochs, 32 minibatches), observed
updates per env as in the paper, observer PPO for 30 updates. --size small: 8 envs (minibatch
size kept at 2048), observer for 15 updates: the same pipeline in a fraction of the time.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.algorithm1 import Algorithm1Config
from lfl_nodes.core.lfl_experiment import OBSERVED, PAPER_TABLE3, ExperimentConfig, run_experiment
from lfl_nodes.core.ppo import PPOConfig

ORACLE_KEYS = ("oracle_observer", "oracle_observer_mean_action", "oracle_normalized", "oracle_normalized_mean_action",
               "oracle_alg1_seconds")  # fmt: skip
SIZES = {
    "paper": {"ppo": {}, "observer_updates": 30},
    "small": {"ppo": {"num_envs": 8, "num_minibatches": 8}, "observer_updates": 15},
}


def curve_lines(results: list[dict], key: str) -> str:
    return "\n".join(f"- seed {r['seed']}: " + "; ".join(
        f"{c['return']:.1f} / {c['mean_action_return']:.1f} / {c['ln_std']:.2f}" for c in r[key])
        for r in results)  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="HalfCheetah-v5", choices=sorted(OBSERVED))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--size", choices=sorted(SIZES), default="paper")
    ap.add_argument(
        "--clone-window",
        type=int,
        default=0,
        help="trajectories pooled for the clone / reward init (0 = all; the paper's is 1)",
    )
    ap.add_argument("--clone-pool-init", action="store_true",
                    help="fit the clone on all trajectories, then fine-tune it on the last --clone-window")  # fmt: skip
    ap.add_argument("--policy-model", choices=["independent", "drift"], default="independent",
                    help="step 1's policies: one fit per trajectory (the paper) or one drift fit on all")  # fmt: skip
    ap.add_argument("--state-head", type=int, default=0, help="hidden units of the reward's state term (0 = off)")
    ap.add_argument("--absorbing-quantile", type=float, default=-1.0,
                    help="absorbing state's reward: this quantile of r on the data (-1 = off, the paper)")  # fmt: skip
    ap.add_argument("--learner-run-updates", type=int, default=ExperimentConfig.learner_run_updates,
                    help="the learner's planned run (its lr / clip decay span), stopped after the last observed "
                         "update; 0 = decay to 0 there")  # fmt: skip
    ap.add_argument("--observer-soft-alpha", type=float, default=0.0,
                    help="the observer's PPO learns from r - this * ln pi (0 = the paper's PPO)")  # fmt: skip
    ap.add_argument("--observer-fixed-std", action="store_true", help="freeze the observer's ln std at the clone's")
    ap.add_argument("--oracle", action="store_true",
                    help="also Algorithm 1 + an observer on the learner's real policies (a reference)")  # fmt: skip
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    size = SIZES[args.size]
    rows, results = [], []
    observer_ppo = {"soft_alpha": args.observer_soft_alpha, "learn_std": not args.observer_fixed_std}
    t_all = time.perf_counter()
    for seed in range(args.seeds):
        cfg = ExperimentConfig(learner=replace(PPOConfig(env_id=args.env, seed=seed), **size["ppo"]),
                               observed=OBSERVED[args.env], observer_updates=size["observer_updates"],
                               learner_run_updates=args.learner_run_updates, observer_ppo=observer_ppo,
                               oracle=args.oracle,
                               algorithm1=Algorithm1Config(seed=seed, clone_window=args.clone_window,
                                                           clone_pool_init=args.clone_pool_init,
                                                           policy_model=args.policy_model,
                                                           state_head=args.state_head,
                                                           absorbing_quantile=args.absorbing_quantile))  # fmt: skip
        t0 = time.perf_counter()
        r = run_experiment(cfg, progress=lambda m, s=seed: logging.info(f"[seed {s}] {m}"))
        r["wall_seconds"] = time.perf_counter() - t0
        results.append(r)
        rows.append([seed, r["learner_first"], r["learner_last"], r["observer"], r["bc"], r["normalized"],
                     r["bc_normalized"], r["learner_first_mean_action"], r["learner_last_mean_action"],
                     r["observer_mean_action"], r["bc_mean_action"], r["normalized_mean_action"],
                     r["bc_normalized_mean_action"], f"{np.mean(r['kl_true']):.4f}",
                     f"{np.mean(r['kl_fitted']):.4f}", r["alg1_seconds"], r["phase_seconds"]["learner"],
                     r["phase_seconds"]["observer"], r["wall_seconds"]]
                    + ([r["oracle_observer"], r["oracle_normalized"], r["oracle_observer_mean_action"],
                        r["oracle_normalized_mean_action"]] if args.oracle else []))  # fmt: skip
        logging.info(f"[seed {seed}] normalised observer {r['normalized']:.2f}, BC {r['bc_normalized']:.2f}")
    norm = np.array([r["normalized"] for r in results])
    bc = np.array([r["bc_normalized"] for r in results])
    norm_m = np.array([r["normalized_mean_action"] for r in results])
    bc_m = np.array([r["bc_normalized_mean_action"] for r in results])
    data = {
        "env": args.env,
        "size": args.size,
        "seeds": [
            {
                k: r[k]
                for k in (
                    "seed",
                    "learner_first",
                    "learner_last",
                    "observer",
                    "bc",
                    "normalized",
                    "bc_normalized",
                    "learner_first_mean_action",
                    "learner_last_mean_action",
                    "observer_mean_action",
                    "bc_mean_action",
                    "normalized_mean_action",
                    "bc_normalized_mean_action",
                    *(ORACLE_KEYS if args.oracle else ()),
                )
            }
            for r in results
        ],  # fmt: skip
        "normalized_mean": float(norm.mean()),
        "normalized_std": float(norm.std()),
        "bc_normalized_mean": float(bc.mean()),
        "normalized_mean_action_mean": float(norm_m.mean()),
        "normalized_mean_action_std": float(norm_m.std()),
        "bc_normalized_mean_action_mean": float(bc_m.mean()),
        "alg1_seconds": float(np.mean([r["alg1_seconds"] for r in results])),
        "phase_seconds": {
            k: float(np.mean([r["phase_seconds"][k] for r in results])) for k in results[0]["phase_seconds"]
        },  # fmt: skip
        "alg1_phase_seconds": results[0]["alg1_phase_seconds"],
        "observer_curves": [r["observer_curve"] for r in results],
        "kl_true": [r["kl_true"] for r in results],
        "kl_fitted": [r["kl_fitted"] for r in results],
        "config": asdict(cfg),
        "ppo_as_run": {"learner": results[-1]["learner_ppo"], "observer": results[-1]["observer_ppo"]},  # last seed's
        "wall_seconds": time.perf_counter() - t_all,
    }
    oracle_md = ""
    if args.oracle:
        o, o_m = (np.array([r[k] for r in results]) for k in ("oracle_normalized", "oracle_normalized_mean_action"))
        data.update(
            oracle_normalized_mean=float(o.mean()),
            oracle_normalized_std=float(o.std()),
            oracle_normalized_mean_action_mean=float(o_m.mean()),
            oracle_normalized_mean_action_std=float(o_m.std()),
            oracle_curves=[r["oracle_curve"] for r in results],
            oracle_kl=[r["oracle_kl"] for r in results],
        )
        oracle_md = (f"\nOracle (Algorithm 1's policies and the observer's start replaced by the learner's real "
                     f"policies, which no observer has: a reference for what estimating both costs; Algorithm 1 "
                     f"{np.mean([r['oracle_alg1_seconds'] for r in results]):.1f} s): **{o.mean():.2f} +- "
                     f"{o.std():.2f}**, on the mean action {o_m.mean():.2f} +- {o_m.std():.2f}. Per seed, at the "
                     f"same updates:\n{curve_lines(results, 'oracle_curve')}\n")  # fmt: skip
    table = markdown_table(
        ["seed", "learner first", "learner last", "observer", "BC", "normalised", "BC normalised", "first (m)",
         "last (m)", "observer (m)", "BC (m)", "normalised (m)", "BC normalised (m)", "KL true", "KL fitted",
         "Alg. 1 s", "learner s", "observer s", "total s"]
        + (["oracle", "oracle normalised", "oracle (m)", "oracle normalised (m)"] if args.oracle else []),
        rows)  # fmt: skip
    at = ", ".join(str(c["update"]) for c in results[0]["observer_curve"])
    curves = curve_lines(results, "observer_curve")
    q = args.absorbing_quantile
    pool_init = ", the clone fine-tuned from a fit on all observed trajectories" if args.clone_pool_init else ""
    soft = f", learning from r - {args.observer_soft_alpha:g} ln pi" if args.observer_soft_alpha else ""
    soft += ", its ln std frozen at the clone's" if args.observer_fixed_std else ""
    clone = f"pools the last {args.clone_window or 'K + 1 (all)'} observed trajectories (the paper: D_K alone)"
    if args.policy_model == "drift":
        clone = ("and the K + 1 per-update policies are one drift model pi(a | s, t_k) fitted on all "
                 "observed trajectories (the paper: one fit per D_k); the clone is its last policy")  # fmt: skip
    run = (f"{cfg.learner_run_updates} updates (the authors' 5M env steps at paper size)" if cfg.learner_run_updates
           else "the observed run only (they reach 0 at the last observed update)")  # fmt: skip
    absorbing = f"the {q:g}-quantile of r on the observed pairs" if q >= 0 else "0 (the paper's; no absorbing state)"
    body = f"""# LfL on {args.env} ({args.size} size), {args.seeds} seeds

True mean episodic return over {cfg.eval_episodes} evaluation episodes (seeds {cfg.eval_seed}..), the same
for every policy. Normalised: 0 = the learner's first observed policy (update {min(cfg.observed)}),
1 = its last (update {max(cfg.observed)}). The learner's lr and clip decay span {run}; it is stopped
after update {max(cfg.observed)}. Observer: PPO for {cfg.observer_updates} updates on the recovered
reward from the cloned last policy{soft}. BC: the cloned last policy itself. Algorithm 1 as in the paper
except: the clone / reward initialisation {clone},
held-out early stopping of the likelihood fits, reward state term {args.state_head or "off"},
absorbing state reward {absorbing}{pool_init}. KL true / fitted: KL(pi_k || pi_k+1) on D_k's successor states,
mean over the observed improvements, of the learner's real policies and of Algorithm 1's fitted ones
(the mean of its rho_k). (m): the same policies acting on their mean action, scored and normalised
the same way (a second score, not the headline: PPO on the recovered reward, whose action term is
alpha_m ln pi_phi, sharpens the clone, so the sampled score alone cannot tell a better mean action from
a narrower std).

{table}

Observer normalised score: **{norm.mean():.2f} +- {norm.std():.2f}** (paper: {PAPER_TABLE3[args.env]}); behaviour
cloning: {bc.mean():.2f} +- {bc.std():.2f}. On the mean action: observer {norm_m.mean():.2f} +- {norm_m.std():.2f},
behaviour cloning {bc_m.mean():.2f} +- {bc_m.std():.2f}.

Observer per seed, at updates {at}: sampled return / mean-action return / mean ln std
(PPO on the recovered reward narrows the clone's std; this says whether its mean action improves too):
{curves}
{oracle_md}
Algorithm 1 phases (seed 0, seconds): {", ".join(f"{k} {v:.1f}" for k, v in results[0]["alg1_phase_seconds"].items())}.
"""
    md = write_results(f"mujoco_{args.env}", data, body, Path(args.results_dir) if args.results_dir else None)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
