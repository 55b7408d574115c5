"""Table 3 (paper sec. 6.2) on MuJoCo -> docs/results/mujoco_<env>.{md,json}.

The experiment is the params file's, the one the three nodes run with
(``--params-file lfl_nodes/config/mujoco_halfcheetah.yaml``): the learner's PPO and observed
window, Algorithm 1's settings, the observer's PPO. ``--set observer.neural_state_head=128``
changes one parameter as if it were written in the file. Each seed's result is saved as it
finishes (``<results-dir>/mujoco_<env>_seeds/``); a rerun with the same experiment resumes.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lfl_nodes.bench.experiment import PAPER_TABLE3, ExperimentConfig, experiment_from_params, run_experiment
from lfl_nodes.bench.results import markdown_table, repo_root, write_results
from lfl_nodes.nodes import params

ORACLE_KEYS = ("oracle_observer", "oracle_observer_mean_action", "oracle_normalized", "oracle_normalized_mean_action",
               "oracle_alg1_seconds")  # fmt: skip


def curve_lines(results: list[dict], key: str) -> str:
    return "\n".join(f"- seed {r['seed']}: " + "; ".join(
        f"{c['return']:.1f} / {c['mean_action_return']:.1f} / {c['ln_std']:.2f}" for c in r[key])
        for r in results)  # fmt: skip


def parse_sets(items: list[str]) -> dict:
    """["observer.neural_state_head=128", ...] -> {"observer.neural_state_head": 128}."""
    try:
        nested = params.parse_sets(items, ("learner", "observer", "observer_policy"))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return {f"{node}.{k}": v for node, kv in nested.items() for k, v in kv.items()}


def run_seeds(cfgs: list[ExperimentConfig], seed_dir: Path) -> list[dict]:
    """Run (or load, when saved for the same config) one experiment per seed, saving each as it ends."""
    seed_dir.mkdir(parents=True, exist_ok=True)
    results, t_run, ran = [], time.perf_counter(), 0
    for i, cfg in enumerate(cfgs):
        seed = cfg.learner.seed
        path = seed_dir / f"seed_{seed}.json"
        config = json.loads(json.dumps(asdict(cfg)))
        if path.exists():
            saved = json.loads(path.read_text())
            if saved.get("config") == config:
                logging.info(f"[seed {seed}] loaded from {path} (same experiment)")
                results.append(saved["result"])
                continue
            logging.info(f"[seed {seed}] {path} is from another experiment: rerunning")
        t0 = time.perf_counter()
        r = run_experiment(cfg, progress=lambda m, s=seed: logging.info(f"[seed {s}] {m}"))
        r["wall_seconds"] = time.perf_counter() - t0
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"config": config, "result": r}))
        tmp.replace(path)
        results.append(r)
        ran += 1
        left = len(cfgs) - i - 1
        eta = (time.perf_counter() - t_run) / ran * left
        logging.info(f"[seed {seed}] normalised observer {r['normalized']:.2f}, BC {r['bc_normalized']:.2f} "
                     f"({i + 1}/{len(cfgs)} seeds, ETA {eta / 60:.0f} min)")  # fmt: skip
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params-file", required=True,
                    help="the nodes' params file, e.g. lfl_nodes/config/mujoco_hopper.yaml")  # fmt: skip
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (shifting every seed of the file)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one parameter of the file (repeatable)")  # fmt: skip
    ap.add_argument("--oracle", action="store_true",
                    help="also Algorithm 1 + an observer on the learner's real policies (a reference)")  # fmt: skip
    ap.add_argument("--results-dir", default="")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    overrides = parse_sets(args.set)
    cfgs = [experiment_from_params(args.params_file, seed, overrides, args.oracle) for seed in range(args.seeds)]
    cfg = cfgs[0]
    env = cfg.learner.env_id
    out_dir = Path(args.results_dir) if args.results_dir else repo_root() / "docs" / "results"
    t_all = time.perf_counter()
    results = run_seeds(cfgs, out_dir / f"mujoco_{env}_seeds")
    rows = [[r["seed"], r["learner_first"], r["learner_last"], r["observer"], r["bc"], r["normalized"],
             r["bc_normalized"], r["learner_first_mean_action"], r["learner_last_mean_action"],
             r["observer_mean_action"], r["bc_mean_action"], r["normalized_mean_action"],
             r["bc_normalized_mean_action"], f"{np.mean(r['kl_true']):.4f}", f"{np.mean(r['kl_fitted']):.4f}",
             r["alg1_seconds"], r["phase_seconds"]["learner"], r["phase_seconds"]["observer"], r["wall_seconds"]]
            + ([r["oracle_observer"], r["oracle_normalized"], r["oracle_observer_mean_action"],
                r["oracle_normalized_mean_action"]] if args.oracle else []) for r in results]  # fmt: skip
    norm = np.array([r["normalized"] for r in results])
    bc = np.array([r["bc_normalized"] for r in results])
    norm_m = np.array([r["normalized_mean_action"] for r in results])
    bc_m = np.array([r["bc_normalized_mean_action"] for r in results])
    data = {
        "env": env,
        "params_file": args.params_file,
        "overrides": overrides,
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
        "wall_seconds": time.perf_counter() - t_all,  # this invocation (resumed seeds cost nothing)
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
    a1, oc = cfg.algorithm1, cfg.observer
    q = a1.absorbing_quantile
    pool_init = ", the clone fine-tuned from a fit on all observed trajectories" if a1.clone_pool_init else ""
    soft = f", learning from r - {oc.soft_alpha:g} ln pi" if oc.soft_alpha else ""
    soft += ", its ln std frozen at the clone's" if not oc.learn_std else ""
    clone = f"pools the last {a1.clone_window or 'K + 1 (all)'} observed trajectories (the paper: D_K alone)"
    if a1.policy_model == "drift":
        clone = ("and the K + 1 per-update policies are one drift model pi(a | s, t_k) fitted on all "
                 "observed trajectories (the paper: one fit per D_k); the clone is its last policy")  # fmt: skip
    run = (f"{cfg.learner_run_updates} updates (the authors' 5M env steps at paper size)" if cfg.learner_run_updates
           else "the observed run only (they reach 0 at the last observed update)")  # fmt: skip
    absorbing = f"the {q:g}-quantile of r on the observed pairs" if q >= 0 else "0 (the paper's; no absorbing state)"
    sets = "".join(f" --set {k}={v}" for k, v in overrides.items())
    body = f"""# LfL on {env}, {args.seeds} seeds

Experiment: `{args.params_file}`{sets}.


True mean episodic return over {cfg.eval_episodes} evaluation episodes (seeds {cfg.eval_seed}..), the same
for every policy. Normalised: 0 = the learner's first observed policy (update {min(cfg.observed)}),
1 = its last (update {max(cfg.observed)}). The learner's lr and clip decay span {run}; it is stopped
after update {max(cfg.observed)}. Observer: PPO for {cfg.observer_updates} updates on the recovered
reward from the cloned last policy{soft}. BC: the cloned last policy itself. Algorithm 1 as in the paper
except: the clone / reward initialisation {clone},
held-out early stopping of the likelihood fits, reward state term {a1.state_head or "off"},
absorbing state reward {absorbing}{pool_init}. KL true / fitted: KL(pi_k || pi_k+1) on D_k's successor states,
mean over the observed improvements, of the learner's real policies and of Algorithm 1's fitted ones
(the mean of its rho_k). (m): the same policies acting on their mean action, scored and normalised
the same way (a second score, not the headline: PPO on the recovered reward, whose action term is
alpha_m ln pi_phi, sharpens the clone, so the sampled score alone cannot tell a better mean action from
a narrower std).

{table}

Observer normalised score: **{norm.mean():.2f} +- {norm.std():.2f}** (paper: {PAPER_TABLE3.get(env, "n/a")}); behaviour
cloning: {bc.mean():.2f} +- {bc.std():.2f}. On the mean action: observer {norm_m.mean():.2f} +- {norm_m.std():.2f},
behaviour cloning {bc_m.mean():.2f} +- {bc_m.std():.2f}.

Observer per seed, at updates {at}: sampled return / mean-action return / mean ln std
(PPO on the recovered reward narrows the clone's std; this says whether its mean action improves too):
{curves}
{oracle_md}
Algorithm 1 phases (seed 0, seconds): {", ".join(f"{k} {v:.1f}" for k, v in results[0]["alg1_phase_seconds"].items())}.
"""
    md = write_results(f"mujoco_{env}", data, body, out_dir)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
