"""observer_train: the observer's policy from a reward checkpoint, with no DDS (after bag_observer,
or on a live observer's checkpoints/).

    observer_train out/offline/checkpoints/reward_v0001.json --out out/policy \\
        --params-file lfl_nodes/config/mujoco_halfcheetah.yaml [--set observer_policy.num_updates=10]

PPO from the checkpoint's cloned policy on its recovered reward, with the observer_policy
section's settings. Every eval_every updates (and after the last) the policy is scored on the true
return, sampled AND on its mean action. Writes DIR/policy_<sha12>.safetensors (a ppo.GaussianActor
state dict) with DIR/policy.json (its normalisation statistics, the settings, the sha256, the commit that
trained it and the one that fitted the reward; core.policy_file.read_policy reads both back,
checked), DIR/curve.csv and DIR/curve.png, and DIR/metrics.csv
(a row per PPO update: losses, KL, entropy, rate, the true returns where scored). The checkpoint is
verified before anything is trained.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import gymnasium as gym
import torch

from lfl_nodes.core.checkpoint import (
    CheckpointError,
    decode_tensors,
    load_checkpoint,
)
from lfl_nodes.core.metrics import MetricsLog, eta_s, ppo_row
from lfl_nodes.core.observer import SwappableReward, observer_ppo
from lfl_nodes.core.policy import evaluate_both, load_actor
from lfl_nodes.core.policy_file import write_policy
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.reward_model import REWARD_KINDS, RewardFunction
from lfl_nodes.core.vector_env import check_env_id
from lfl_nodes.nodes.common import apply_network_rule
from lfl_nodes.nodes.observer_policy import PPO_DEFAULTS, ObserverPolicyConfig
from lfl_nodes.nodes.params import ParamsFileError, build_config, params_section


def configs(params_file: str, sets: dict) -> tuple[ObserverPolicyConfig, PPOConfig]:
    """The observer_policy section of a params file (+ ``sets``) as the node would read it."""
    known = {f.name for c in (ObserverPolicyConfig, PPOConfig) for f in fields(c)}
    values = {**(params_section(params_file, "observer_policy", known) if params_file else {}), **sets}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ParamsFileError(params_file or "--set", f"unknown observer_policy parameter(s) {', '.join(unknown)}")

    return build_config(ObserverPolicyConfig, values), build_config(PPOConfig, values, **PPO_DEFAULTS)


def train_policy(checkpoint: str | Path, out: str | Path, node_cfg: ObserverPolicyConfig, ppo: PPOConfig,
                 progress=print, reward_fn=None) -> list[dict]:  # fmt: skip
    """Train, score and save; returns the curve (one dict per evaluation). ``reward_fn(obs, act,
    next_obs)``: trains on it instead of the checkpoint's reward, from the same clone with the same
    PPO and evaluation (a control, e.g. core.controls)."""
    out = Path(out)
    if out.exists():
        raise CheckpointError(f"{out}: output directory exists")
    header, weights, policy_bytes = load_checkpoint(Path(checkpoint))
    if header.architecture.get("kind") not in REWARD_KINDS or not policy_bytes:
        raise CheckpointError(f"{checkpoint}: needs a neural reward with its cloned policy")
    env_id = node_cfg.env_id if node_cfg.env_id != "gridworld" else header.env_id
    as_torch = lambda d: {k: torch.as_tensor(v) for k, v in d.items()}  # noqa: E731
    reward_state = as_torch(decode_tensors(weights, header.sha256, str(checkpoint)))
    actor = as_torch(decode_tensors(policy_bytes, header.policy_sha256, f"{checkpoint} policy"))
    cfg = replace(ppo, env_id=env_id, record_env=-1, publish_envs="")
    reward = _checked_reward(checkpoint, header, reward_state, actor, env_id, cfg.hidden)
    stats = header.norm

    def score(a) -> dict[str, float]:
        s = evaluate_both(a, stats, env_id, node_cfg.eval_episodes, node_cfg.eval_seed, cfg.hidden, cfg.clip_obs)
        return {"return": s.sampled, "mean_action_return": s.mean_action}

    out.mkdir(parents=True)
    metrics, updates, t0 = MetricsLog(out / "curve.csv"), MetricsLog(out / "metrics.csv"), time.perf_counter()
    curve = [{"update": 0, **score(actor)}]  # the clone
    metrics.write(**curve[0])
    progress(f"clone: true return {curve[0]['return']:.1f}, on the mean action {curve[0]['mean_action_return']:.1f}")
    last = actor
    for u in observer_ppo(cfg, actor, stats, SwappableReward(reward_fn or reward, header.version)):
        k, last = u.policy_index + 1, u.after.actor
        pace = f"{u.steps_per_second:.0f} steps/s, ETA {eta_s(k, cfg.num_updates, time.perf_counter() - t0):.0f} s"
        if k == cfg.num_updates or (node_cfg.eval_every > 0 and k % node_cfg.eval_every == 0):
            curve.append({"update": k, **score(last)})
            metrics.write(**curve[-1])
            updates.write(**ppo_row(u, return_mean=curve[-1]["return"],
                                    mean_action_return=curve[-1]["mean_action_return"]))  # fmt: skip
            progress(f"update {k}/{cfg.num_updates}: true return {curve[-1]['return']:.1f}, on the mean action "
                     f"{curve[-1]['mean_action_return']:.1f} ({pace})")  # fmt: skip
        else:
            updates.write(**ppo_row(u, return_mean=math.nan, mean_action_return=math.nan))
            progress(f"update {k}/{cfg.num_updates} ({pace})")
    metrics.close()
    updates.close()
    write_policy(out, last, stats, cfg.hidden, checkpoint=str(checkpoint), reward_sha256=header.sha256, env_id=env_id,
                 trained_on="checkpoint" if reward_fn is None else "reward_fn", ppo=asdict(cfg), curve=curve,
                 reward_commit=header.commit)  # fmt: skip
    _plot(curve, out / "curve.png", env_id)
    return curve


def _checked_reward(checkpoint, header, reward_state, actor, env_id: str, hidden: int) -> RewardFunction:
    """The checkpoint's reward, once its reward and clone are known to fit ``env_id`` (the checks
    the observer_policy node makes on a model): CheckpointError naming the file otherwise, before
    any output is made."""
    try:
        check_env_id(env_id)
        probe = gym.make(env_id)
        dims = (probe.observation_space.shape[0], probe.action_space.shape[0])
        probe.close()
    except (ValueError, IndexError, TypeError, gym.error.Error) as e:
        raise CheckpointError(f"{checkpoint}: no continuous Gymnasium env {env_id!r} to train on ({e})") from None
    arch = header.architecture
    if (arch.get("obs_dim"), arch.get("act_dim")) != dims:
        raise CheckpointError(f"{checkpoint}: a reward for (obs, act) = ({arch.get('obs_dim')}, "
                              f"{arch.get('act_dim')}), {env_id} has {dims}")  # fmt: skip
    if not all(torch.isfinite(v).all() for v in (*reward_state.values(), *actor.values())):
        raise CheckpointError(f"{checkpoint}: weights that are not finite (NaN or Inf)")
    try:
        load_actor(actor, *dims, hidden)
        return RewardFunction(reward_state, arch, header.norm)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{checkpoint}: does not load for {env_id} with hidden {hidden} "
                              f"({type(e).__name__}: {str(e).splitlines()[0]})") from None  # fmt: skip


def _plot(curve: list[dict], path: Path, env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = [c["update"] for c in curve]
    ax.plot(x, [c["return"] for c in curve], "o-", label="sampled actions")
    ax.plot(x, [c["mean_action_return"] for c in curve], "s--", label="mean action")
    ax.set_xlabel("observer PPO update (0 = the clone)")
    ax.set_ylabel("true return")
    ax.set_title(f"observer policy on {env_id}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    import yaml

    ap = argparse.ArgumentParser(prog="observer_train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("checkpoint", help="a reward_vNNNN.json")
    ap.add_argument("--out", required=True, help="output directory (must not exist)")
    ap.add_argument("--params-file", default="", help="its observer_policy section sets the PPO and evaluation")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="one observer_policy parameter")
    ns = ap.parse_args(args)
    try:
        sets = {}
        for item in ns.set:
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"--set {item!r}: expected KEY=VALUE")
            sets[key.removeprefix("observer_policy.")] = yaml.safe_load(value)
        node_cfg, ppo = configs(ns.params_file, sets)
        train_policy(ns.checkpoint, ns.out, node_cfg, ppo)
    except (CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2 if not isinstance(e, CheckpointError) else 1) from None
    print(f"policy written: {Path(ns.out) / 'policy.json'} (core.policy_file.read_policy loads it)")
