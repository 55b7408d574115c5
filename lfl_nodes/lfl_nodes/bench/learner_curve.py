"""Does the learner learn inside its observed window? Its true return over a whole run, both modes,
beside the zero action's -> docs/results/learner_curve_<env>.{md,json,png}.

    scripts/bench_learner_curve --params-file lfl_nodes/config/mujoco_ant.yaml --run-updates 76

The learner section of the params file (PPOConfig, publish_from / publish_every, eval_episodes,
eval_seed) runs as the learner node runs it, without DDS; every ``--every`` updates and at each
observed policy it is scored on the fixed evaluation episodes, sampled AND on its mean action. The
zero action on the same episodes is the floor a locomotion task's window should clear (Ant-v5 pays
1 per step alive: standing still scores about 1000). The window is fit for LfL when its last policy
beats the zero action and the last beats the first, in the mode reported.
"""

from __future__ import annotations

import argparse
import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from lfl_nodes.bench.params import add_params_args, read_args, section_config
from lfl_nodes.bench.results import markdown_table, write_results
from lfl_nodes.core.policy import evaluate_both, zero_action_return
from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.core.provenance import shown_path


def run(cfg: PPOConfig, observed: list[int], every: int, episodes: int, seed: int, progress=print) -> list[dict]:
    """A row per scored update (every ``every``-th, each observed one and the last)."""
    rows, t0 = [], time.perf_counter()
    for u in train(replace(cfg, record_env=-1, publish_envs="")):
        k = u.policy_index
        if k % every and k not in observed and k != cfg.num_updates - 1:
            continue
        s = evaluate_both(u.policy.actor, u.policy.norm, cfg.env_id, episodes, seed, cfg.hidden, cfg.clip_obs)
        train_return = float(np.mean(u.episode_returns)) if u.episode_returns else float("nan")
        rows.append({"update": k, "env_steps": u.env_steps, "observed": k in observed, "train_return": train_return,
                     "sampled": s.sampled, "mean_action": s.mean_action})  # fmt: skip
        done, el = k + 1, time.perf_counter() - t0
        progress(f"  policy {k}/{cfg.num_updates - 1}: sampled {s.sampled:.1f}, mean action {s.mean_action:.1f} "
                 f"({u.env_steps / el:.0f} steps/s, ETA {(cfg.num_updates - done) * el / done:.0f} s)")  # fmt: skip
    return rows


def verdict(rows: list[dict], zero: float) -> dict:
    obs = [r for r in rows if r["observed"]]
    if not obs:
        return {}
    first, last = obs[0], obs[-1]
    return {mode: {"first": first[mode], "last": last[mode], "above_zero_action": last[mode] > zero,
                   "rising": last[mode] > first[mode]} for mode in ("sampled", "mean_action")}  # fmt: skip


def plot(rows: list[dict], zero: float, observed: list[int], path: Path, env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ks = [r["update"] for r in rows]
    ax.plot(ks, [r["sampled"] for r in rows], "o-", label="sampled")
    ax.plot(ks, [r["mean_action"] for r in rows], "s-", label="mean action")
    ax.axhline(zero, color="k", ls=":", label="zero action")
    if observed:
        ax.axvspan(min(observed), max(observed), color="C2", alpha=0.15, label="observed window")
    ax.set_xlabel("learner policy (update index)")
    ax.set_ylabel("true return")
    ax.set_title(f"{env_id}: the learner's run")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _args(argv: list[str] | None):
    """The command line, checked, and the learner's PPO and node settings (num_updates as run)."""
    from lfl_nodes.nodes.learner import LearnerNodeConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_params_args(ap, "mujoco_ant.yaml")
    ap.add_argument("--every", type=int, default=5, help="score every N-th update (default 5)")
    ap.add_argument("--run-updates", type=int, default=0,
                    help="run the learner this long, past the file's window (default: its num_updates; at most "
                         "anneal_updates, whose decay the run keeps)")  # fmt: skip
    ap.add_argument("--tag", default="", help="results as learner_curve_<env>_<tag> (another budget beside the file's)")
    args = ap.parse_args(argv)
    sections = read_args(args, ("learner",))
    cfg, node = section_config(sections, "learner", PPOConfig), section_config(sections, "learner", LearnerNodeConfig)
    if args.every < 1:
        raise SystemExit(f"error: --every must be >= 1, got {args.every}")
    if args.tag and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        raise SystemExit(f"error: --tag may hold letters, digits, '_', '.' and '-' only, got {args.tag!r}")
    if args.run_updates:
        # The window's policies are the node's only if the lr / clip decay is the run's whole plan.
        if args.run_updates < cfg.num_updates or (cfg.anneal and not cfg.anneal_updates):
            raise SystemExit(
                f"error: --run-updates {args.run_updates} needs at least the file's num_updates "
                f"({cfg.num_updates}) and, with anneal, an anneal_updates fixing the decay"
            )
    return args, cfg, node


def _report(args, cfg: PPOConfig, node, observed: list[int], episodes: int, zero: float, rows: list[dict]) -> Path:
    """learner_curve_<env>[_<tag>].{md,json,png}; returns the markdown's path."""
    v = verdict(rows, zero)
    name = f"learner_curve_{cfg.env_id}" + (f"_{args.tag}" if args.tag else "")
    table = markdown_table(["update", "env steps", "observed", "train return", "sampled", "mean action"],
                           [[r["update"], r["env_steps"], "yes" if r["observed"] else "", r["train_return"],
                             r["sampled"], r["mean_action"]] for r in rows])  # fmt: skip
    window = f"{observed[0]}..{observed[-1]} every {node.publish_every}" if observed else "none"
    sets = "".join(f" --set {s}" for s in args.set)
    extend = (
        (f" --run-updates {args.run_updates}" if args.run_updates else "")
        + f" --every {args.every}"
        + (f" --tag {args.tag}" if args.tag else "")
    )
    lines = [
        f"# {cfg.env_id}: the learner's true return over its run",
        "",
        f"`scripts/bench_learner_curve --params-file {shown_path(args.params_file)}{sets}{extend}`: the learner "
        f"section's PPO ({cfg.num_envs} envs x {cfg.num_steps} steps, lr / clip decay over "
        f"{cfg.anneal_updates or cfg.num_updates} updates), {episodes} evaluation episodes from seed "
        f"{node.eval_seed}.",
        "",
        f"Zero action on the same episodes: **{zero:.1f}**. Observed window: policies {window}.",
        "",
    ]
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    for mode, x in v.items():
        lines.append(f"- {mode}: first observed {x['first']:.1f}, last {x['last']:.1f}; above the zero "
                     f"action: {yes(x['above_zero_action'])}; rising: {yes(x['rising'])}")  # fmt: skip
    md = write_results(name, {"env_id": cfg.env_id, "params_file": shown_path(args.params_file), "sets": args.set,
                              "zero_action": zero, "observed": observed, "rows": rows, "verdict": v},
                       "\n".join([*lines, "", table, "", f"![curve]({name}.png)"]),
                       Path(args.results_dir) if args.results_dir else None)  # fmt: skip
    plot(rows, zero, observed, md.with_suffix(".png"), cfg.env_id)
    return md


def main(argv: list[str] | None = None) -> None:
    args, cfg, node = _args(argv)
    observed = list(range(node.publish_from, cfg.num_updates, node.publish_every))  # the file's window
    if args.run_updates:
        cfg = replace(cfg, num_updates=args.run_updates)
    episodes = node.eval_episodes or 10
    print(f"{cfg.env_id}: {cfg.num_updates} updates of {cfg.num_envs} x {cfg.num_steps}, scored every {args.every}")
    zero = zero_action_return(cfg.env_id, episodes, node.eval_seed)
    rows = run(cfg, observed, args.every, episodes, node.eval_seed)
    print(f"written {_report(args, cfg, node, observed, episodes, zero, rows)}")


if __name__ == "__main__":
    main()
