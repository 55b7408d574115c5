"""Table 3 harness (spec sec. 5): learner PPO -> recorded trajectories -> Algorithm 1 ->
observer PPO on the recovered reward, with behaviour cloning of the last policy as baseline,
all scored by true episodic return on one fixed set of evaluation seeds.

``experiment_from_params`` reads the experiment from the params file the three nodes run with
(lfl_nodes/config/mujoco_<env>.yaml): the harness has no settings of its own."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.core.algorithm1 import Algorithm1Config, fit_reward
from lfl_nodes.core.evaluation import normalized_score
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.observer import train_observer
from lfl_nodes.core.ppo import GaussianActor, PolicySnapshot, PPOConfig, evaluate, train

log = logging.getLogger("lfl.experiment")

PAPER_TABLE3 = {"Reacher-v5": "1.54 +- 0.11", "Hopper-v5": "-0.99 +- 0.78", "HalfCheetah-v5": "1.40 +- 0.25",
                "Ant-v5": "1.53 +- 0.60"}  # fmt: skip


@dataclass
class ExperimentConfig:
    learner: PPOConfig = field(default_factory=PPOConfig)
    observed: list[int] = field(default_factory=lambda: list(range(30, 41)))  # HalfCheetah's (paper sec. 6.2)
    algorithm1: Algorithm1Config = field(default_factory=Algorithm1Config)
    observer_updates: int = 30  # the observer's PPO updates on the recovered reward
    # The learner's planned run, which its lr / clip decay spans; it is stopped after the last
    # observed update. The authors' learner runs 5M env steps (76 updates of 65,536), so the
    # observed updates sit half-way down the decay. 0 = the decay spans only the run up to the last
    # observed update (this harness before f141571: the observed improvements then ran at 27 % to
    # 5 % of the learning rate, and the observed policies were nearly identical).
    learner_run_updates: int = 76
    eval_episodes: int = 10
    eval_seed: int = 10_000
    # PPOConfig fields the observer's PPO sets apart from the learner's (e.g. soft_alpha, learn_std):
    # the learner's settings must stay the paper's, or the observed data changes with them.
    observer_ppo: dict = field(default_factory=dict)
    # Also run Algorithm 1 on the learner's real policies (step 1 and pi_phi exact, nothing estimated
    # from the observed pairs) and an observer on that reward from the real last policy: a reference
    # for what estimating both costs (not a bound: PPO on the reward is itself noisy).
    oracle: bool = False
    # The observer's PPO as the observer_policy node runs it (from its params-file section); None =
    # the learner's settings with observer_ppo applied, seed + 1.
    observer: PPOConfig | None = None


def run_experiment(cfg: ExperimentConfig, progress=log.info) -> dict:
    """One seed. Returns true returns of the learner's first/last observed policy, the observer and
    behaviour cloning, their normalised scores, and wall time per phase."""
    if cfg.oracle and cfg.algorithm1.clip_obs != cfg.learner.clip_obs:
        raise ValueError(f"oracle: Algorithm 1's clip_obs ({cfg.algorithm1.clip_obs}) must be the learner's "
                         f"({cfg.learner.clip_obs}) to run its policies as they ran")  # fmt: skip
    n = max(cfg.observed) + 1
    if cfg.learner_run_updates and cfg.learner_run_updates < n:
        raise ValueError(f"learner_run_updates ({cfg.learner_run_updates}) must be 0 or at least the last observed "
                         f"update + 1 ({n})")  # fmt: skip
    lc = replace(cfg.learner, num_updates=n, anneal_updates=cfg.learner_run_updates)
    env = lc.env_id
    phases, observed, snaps = {}, [], {}
    t0 = time.perf_counter()
    for u in train(lc):
        if u.policy_index in cfg.observed:
            observed.append(u.trajectory)
            snaps[u.policy_index] = u.policy
        ret = sum(u.episode_returns) / max(len(u.episode_returns), 1)
        progress(f"learner update {u.policy_index + 1}/{lc.num_updates}: train return {ret:.1f}, "
                 f"{u.steps_per_second:.0f} steps/s")  # fmt: skip
    phases["learner"] = time.perf_counter() - t0

    def score(actor, mean, var, count, deterministic=False):
        return evaluate(actor, (mean, var, count), env, cfg.eval_episodes, cfg.eval_seed, lc.hidden, lc.clip_obs,
                        deterministic)[0]  # fmt: skip

    t0 = time.perf_counter()
    first, last = snaps[min(snaps)], snaps[max(snaps)]
    j_first = score(first.actor, first.obs_mean, first.obs_var, first.obs_count)
    j_last = score(last.actor, last.obs_mean, last.obs_var, last.obs_count)
    # The second score, every policy acting on its mean action (SB3's evaluate_policy default). PPO
    # on a reward whose action term is alpha_m ln pi_phi(a|s) sharpens the clone towards its mean,
    # so the sampled score alone cannot tell a better mean action from a narrower std.
    j_first_mean = score(first.actor, first.obs_mean, first.obs_var, first.obs_count, deterministic=True)
    j_last_mean = score(last.actor, last.obs_mean, last.obs_var, last.obs_count, deterministic=True)
    phases["evaluation"] = time.perf_counter() - t0

    kl_true = [snapshot_kl(snaps[a.policy_index], snaps[b.policy_index], a.next_observations, lc.hidden, lc.clip_obs)
               for a, b in zip(observed[:-1], observed[1:], strict=True)]  # fmt: skip
    t0 = time.perf_counter()
    model = fit_reward(observed, cfg.algorithm1)
    phases["algorithm1"] = time.perf_counter() - t0
    st = (model.obs_mean, model.obs_var, model.obs_count)  # the clone's and so the observer's normalisation
    j_bc = score(model.cloned_policy, *st)
    j_bc_mean = score(model.cloned_policy, *st, deterministic=True)
    progress(f"Algorithm 1 in {phases['algorithm1']:.1f} s; learner first {j_first:.1f}, last {j_last:.1f}, "
             f"BC {j_bc:.1f}")  # fmt: skip

    if cfg.observer is not None:
        oc = replace(cfg.observer, num_updates=cfg.observer_updates, anneal_updates=0, **cfg.observer_ppo)
    else:
        oc = replace(cfg.learner, num_updates=cfg.observer_updates, anneal_updates=0, seed=cfg.learner.seed + 1,
                     **cfg.observer_ppo)  # fmt: skip

    def observe(reward_model, name):
        st = (reward_model.obs_mean, reward_model.obs_var, reward_model.obs_count)
        curve = []
        for u in train_observer(reward_model, oc):
            n = u.policy_index + 1
            if n % 10 == 0 or n == oc.num_updates:
                # Sampled and mean-action returns with the std: tells narrowing onto the clone's mean
                # apart from a mean action that gets better.
                curve.append({"update": n, "return": score(u.after.actor, *st),
                              "mean_action_return": score(u.after.actor, *st, deterministic=True),
                              "ln_std": float(u.after.actor["log_std"].mean())})  # fmt: skip
            progress(f"{name} update {n}/{oc.num_updates}: {u.steps_per_second:.0f} steps/s")
        return curve

    t0 = time.perf_counter()
    curve = observe(model, "observer")
    phases["observer"] = time.perf_counter() - t0
    j_obs, j_obs_mean = curve[-1]["return"], curve[-1]["mean_action_return"]
    oracle = {}
    if cfg.oracle:
        t0 = time.perf_counter()
        true_model = fit_reward(observed, cfg.algorithm1, policies={k: s.actor for k, s in snaps.items()})
        o_curve = observe(true_model, "oracle observer")
        phases["oracle"] = time.perf_counter() - t0
        o, o_mean = o_curve[-1]["return"], o_curve[-1]["mean_action_return"]
        oracle = {"oracle_observer": o, "oracle_observer_mean_action": o_mean,
                  "oracle_alg1_seconds": sum(true_model.seconds.values()),
                  "oracle_normalized": normalized_score(o, j_first, j_last),
                  "oracle_normalized_mean_action": normalized_score(o_mean, j_first_mean, j_last_mean),
                  "oracle_curve": o_curve, "oracle_kl": true_model.kl_per_update}  # fmt: skip
    return {
        "seed": cfg.learner.seed,
        "learner_first": j_first,
        "learner_last": j_last,
        "learner_first_mean_action": j_first_mean,
        "learner_last_mean_action": j_last_mean,
        "observer": j_obs,
        "observer_mean_action": j_obs_mean,
        "bc": j_bc,
        "bc_mean_action": j_bc_mean,
        "normalized": normalized_score(j_obs, j_first, j_last),
        "bc_normalized": normalized_score(j_bc, j_first, j_last),
        "normalized_mean_action": normalized_score(j_obs_mean, j_first_mean, j_last_mean),
        "bc_normalized_mean_action": normalized_score(j_bc_mean, j_first_mean, j_last_mean),
        "alg1_seconds": phases["algorithm1"],
        "alg1_phase_seconds": model.seconds,
        "absorbing_reward": model.architecture["absorbing_reward"],
        "phase_seconds": phases,
        "observer_curve": curve,
        "kl_true": kl_true,  # KL(pi_k || pi_k+1) of the learner's real consecutive observed policies
        "kl_fitted": model.kl_per_update,  # the same, as Algorithm 1's fitted policies have it
        # The PPO settings as run (cfg.learner is the base both derive from: its num_updates and
        # anneal_updates are replaced by the observed window and learner_run_updates).
        "learner_ppo": asdict(lc),
        "observer_ppo": asdict(oc),
        **oracle,
    }


def snapshot_kl(p: PolicySnapshot, q: PolicySnapshot, obs: np.ndarray, hidden: int, clip: float) -> float:
    """Mean over obs of KL(p(.|s) || q(.|s)), each policy with its own normalisation."""
    dists = []
    for snap in (p, q):
        with torch.random.fork_rng(devices=[]):  # as evaluate(): leave the global torch RNG alone
            actor = GaussianActor(obs.shape[1], snap.actor["log_std"].shape[0], hidden)
        actor.load_state_dict(snap.actor)
        norm = RunningMeanStd(obs.shape[1])
        norm.mean, norm.var = snap.obs_mean, snap.obs_var
        with torch.no_grad():
            dists.append(actor.dist(torch.as_tensor(norm.normalize(obs, clip))))
    return float(torch.distributions.kl_divergence(*dists).sum(-1).mean())


def experiment_from_params(path: str | Path, seed: int | None = None, overrides: dict | None = None,
                           oracle: bool = False) -> ExperimentConfig:  # fmt: skip
    """The experiment of a params file: the learner section's PPO and observed window (publish_from,
    publish_every, num_updates, anneal_updates as the planned run), the observer section's
    Algorithm 1 (neural_*), the observer_policy section's PPO. ``seed`` shifts the learner's, the
    observer's and Algorithm 1's seeds by the same amount from the file's. ``overrides``:
    {"section.key": value}, applied as if written in the file."""
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.nodes.learner import LearnerNodeConfig  # nodes import rclpy: only when asked
    from lfl_nodes.nodes.observer import ObserverNodeConfig
    from lfl_nodes.nodes.observer_policy import ObserverPolicyConfig
    from lfl_nodes.nodes.params import ParamsFileError, build_config, params_section

    names = lambda *classes, prefix="": {prefix + f.name for c in classes for f in fields(c)}  # noqa: E731
    known = {"learner": names(PPOConfig, LearnerNodeConfig),
             "observer": names(ObserverNodeConfig, TabularAlgorithm1Config) | names(Algorithm1Config, prefix="neural_"),
             "observer_policy": names(PPOConfig, ObserverPolicyConfig)}  # fmt: skip
    sections = {node: params_section(path, node, keys) for node, keys in known.items()}
    for key, value in (overrides or {}).items():
        node, _, name = key.partition(".")
        if node not in known or name not in known[node]:
            raise ParamsFileError(path, f"override {key!r}: no such parameter")
        sections[node][name] = value

    build = build_config
    learner, node = build(PPOConfig, sections["learner"]), build(LearnerNodeConfig, sections["learner"])
    observer = build(PPOConfig, sections["observer_policy"])
    alg1 = build(Algorithm1Config, sections["observer"], prefix="neural_")
    if observer.env_id != learner.env_id:
        raise ParamsFileError(
            path, f"observer_policy env_id {observer.env_id!r} is not the learner's {learner.env_id!r}"
        )
    shift = 0 if seed is None else seed - learner.seed
    observed = list(range(node.publish_from, learner.num_updates, node.publish_every))
    return ExperimentConfig(
        learner=replace(learner, seed=learner.seed + shift),
        observed=observed,
        algorithm1=replace(alg1, seed=alg1.seed + shift),
        observer_updates=observer.num_updates,
        learner_run_updates=learner.anneal_updates,
        eval_episodes=node.eval_episodes,
        eval_seed=node.eval_seed,
        oracle=oracle,
        observer=replace(observer, seed=observer.seed + shift),
    )
