"""Table 3 harness (spec sec. 5, docs/results/table3.md): learner PPO -> recorded trajectories ->
reward learners (Algorithm 1 and its rival T-REX-time) -> PPO from the same clone on each arm's
reward, all scored by true episodic return on one fixed set of evaluation seeds, sampled and on the
mean action, and each learned reward's return correlated with the true return on held-out segments.

Arms (``ARMS``; every PPO arm has the same data, clone, PPO settings and budget):
- lfl: Algorithm 1's reward; clone_reward: its step 3 alone (alpha_m ln pi_phi); zero_reward: r = 0;
  trex_time: T-REX with time-order preferences; true_reward: the environment's reward (a reference);
- bc: the clone itself; learner_last: the learner's last observed policy (no PPO).

``experiment_from_params`` reads the experiment from the params file the three nodes run with
(lfl_nodes/config/mujoco_<env>.yaml): the harness has no settings of its own."""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.core.algorithm1 import Algorithm1Config, fit_reward
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.controls import clone_reward_model, zero_reward
from lfl_nodes.core.evaluation import normalized_score
from lfl_nodes.core.metrics import MetricsLog, eta_s, ppo_row
from lfl_nodes.core.observer import reward_function, train_from_clone
from lfl_nodes.core.policy import evaluate_both, load_actor, run_episodes
from lfl_nodes.core.ppo import PolicySnapshot, PPOConfig, train
from lfl_nodes.core.reward_quality import draw_segments, return_correlation
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.trex import TrexConfig, fit_trex

log = logging.getLogger("lfl.experiment")

PAPER_TABLE3 = {"Reacher-v5": "1.54 +- 0.11", "Hopper-v5": "-0.99 +- 0.78", "HalfCheetah-v5": "1.40 +- 0.25",
                "Ant-v5": "1.53 +- 0.60"}  # fmt: skip
PPO_ARMS = ("lfl", "clone_reward", "zero_reward", "trex_time", "true_reward")  # PPO from the clone on each
ARMS = (*PPO_ARMS, "bc", "learner_last")
MODES = ("sampled", "mean_action")


@dataclass
class ExperimentConfig:
    learner: PPOConfig = field(default_factory=PPOConfig)
    observed: list[int] = field(default_factory=lambda: list(range(30, 41)))  # HalfCheetah's (paper sec. 6.2)
    algorithm1: Algorithm1Config = field(default_factory=Algorithm1Config)
    trex: TrexConfig = field(default_factory=TrexConfig)
    observer_updates: int = 30  # the observer's PPO updates on each arm's reward
    # The learner's planned run, which its lr / clip decay spans; it is stopped after the last
    # observed update. The authors' learner runs 5M env steps (76 updates of 65,536), so the
    # observed updates sit half-way down the decay. 0 = the decay spans only the run up to the last
    # observed update (the observed improvements then run at 27 % to 5 % of the learning rate, and
    # the observed policies are nearly identical).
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
    arms: tuple[str, ...] = PPO_ARMS  # the PPO arms to run (bc and learner_last are always scored)
    # Reward correlation: segments of corr_min..corr_max steps drawn from corr_episodes episodes of
    # each of corr_heldout unobserved learner policies, the first and last observed ones and every
    # PPO arm's final policy (sampled actions, seeds corr_seed..).
    corr_segments: int = 100
    corr_min: int = 50
    corr_max: int = 1000
    corr_episodes: int = 2
    corr_heldout: int = 4
    corr_seed: int = 20_000

    def __post_init__(self):
        unknown = set(self.arms) - set(PPO_ARMS)
        if unknown:
            raise ValueError(f"unknown arms {sorted(unknown)}; the PPO arms are {', '.join(PPO_ARMS)}")
        if not self.observed or min(self.observed) < 0:
            raise ValueError(f"observed must name learner updates >= 0, got {self.observed}")
        check_range(self, "observer_updates eval_episodes corr_min corr_episodes", 1)
        check_range(self, "learner_run_updates eval_seed corr_segments corr_heldout corr_seed", 0)
        check_range(self, "corr_max", self.corr_min)


def heldout_policies(cfg: ExperimentConfig) -> list[int]:
    """Up to corr_heldout learner updates the observer never sees, evenly spread over the run so far."""
    unseen = [k for k in range(max(cfg.observed) + 1) if k not in cfg.observed]
    if len(unseen) <= cfg.corr_heldout:
        return unseen
    return [unseen[int(i)] for i in np.linspace(0, len(unseen) - 1, cfg.corr_heldout).round()]


@dataclass
class LearnerRun:
    """What the learner phase leaves for the arms: its observed trajectories (every recorded env of
    a policy concatenated) and policies, by policy index. Several experiments that differ only after
    the learner (Algorithm 1, the observer) share one run (bench/ablations.py)."""

    key: str  # learner_key() of the experiments it serves
    trajectories: dict[int, Trajectory]
    snaps: dict[int, PolicySnapshot]
    seconds: float
    metrics: list[dict] = field(default_factory=list)  # a metrics row per update (core.metrics.ppo_row)


def learner_config(cfg: ExperimentConfig) -> PPOConfig:
    """The learner's PPO as run: stopped after the last observed update, its decay over the planned run."""
    n = max(cfg.observed) + 1
    if cfg.learner_run_updates and cfg.learner_run_updates < n:
        raise ValueError(f"learner_run_updates ({cfg.learner_run_updates}) must be 0 or at least the last observed "
                         f"update + 1 ({n})")  # fmt: skip
    return replace(cfg.learner, num_updates=n, anneal_updates=cfg.learner_run_updates)


def learner_key(cfg: ExperimentConfig) -> str:
    """Equal for two experiments exactly when their learner runs are the same run."""
    return json.dumps(asdict(learner_config(cfg)), sort_keys=True)


def run_learner(cfg: ExperimentConfig, progress=log.info, keep: set[int] | None = None) -> LearnerRun:
    """The learner's PPO, keeping the trajectories and policies of the observed and held-out
    updates (and of ``keep``: other experiments' windows on the same run)."""
    lc = learner_config(cfg)
    wanted = set(cfg.observed) | set(heldout_policies(cfg)) | (keep or set())
    trajs, snaps, rows = {}, {}, []
    t0 = time.perf_counter()
    for u in train(lc):
        if u.policy_index in wanted:
            trajs[u.policy_index] = Trajectory.concatenate(u.trajectories)
            snaps[u.policy_index] = u.policy
        ret = sum(u.episode_returns) / len(u.episode_returns) if u.episode_returns else math.nan
        rows.append(ppo_row(u, train_return=ret))
        k = u.policy_index + 1
        progress(f"learner update {k}/{lc.num_updates}: train return {ret:.1f}, {u.steps_per_second:.0f} steps/s, "
                 f"ETA {eta_s(k, lc.num_updates, time.perf_counter() - t0):.0f} s")  # fmt: skip
    return LearnerRun(learner_key(cfg), trajs, snaps, time.perf_counter() - t0, rows)


@dataclass
class _Seed:
    """What one seed's phases share: its settings, where its metrics go, its wall time per phase."""

    cfg: ExperimentConfig
    lc: PPOConfig  # the learner's PPO as run
    progress: Callable[[str], None]
    metrics_dir: Path | None
    phases: dict[str, float] = field(default_factory=dict)

    def metrics(self, name: str) -> MetricsLog:
        return MetricsLog(Path(self.metrics_dir) / f"{name}.csv" if self.metrics_dir is not None else None)

    def write_rows(self, name: str, rows: list[dict]) -> None:
        out = self.metrics(name)
        for row in rows:
            out.write(**row)
        out.close()

    def fit_progress(self, name: str):
        """Algorithm 1's (T-REX's) phases as progress lines: each as it ends, the running one with its step and ETA."""

        def report(phase: str, seconds: float, done: bool, at) -> None:
            where = f" ({at})" if at is not None else ""
            self.progress(f"{name}: {phase} {'done in' if done else 'running,'} {seconds:.1f} s{where}")

        return report

    def fit_row(self, name: str, m, seconds: float) -> None:
        out = self.metrics(name)
        kl = float(np.mean(m.kl_per_update)) if m.kl_per_update else math.nan  # the fitted policies' KL per update
        observed = self.cfg.observed
        out.write(policies=f"{min(observed)}..{max(observed)}", num_policies=len(observed),
                  seconds=seconds, kl_mean=kl, loss=m.losses, phase_seconds=m.seconds)  # fmt: skip
        out.close()

    def score(self, snap: PolicySnapshot) -> dict[str, float]:
        """True return, sampled and on the mean action (SB3's evaluate_policy default). PPO on a reward
        whose action term is alpha_m ln pi_phi(a|s) sharpens the clone towards its mean, so the
        sampled score alone cannot tell a better mean action from a narrower std."""
        cfg, lc = self.cfg, self.lc
        s = evaluate_both(snap.actor, snap.norm, lc.env_id, cfg.eval_episodes, cfg.eval_seed, lc.hidden, lc.clip_obs)
        return {"sampled": s.sampled, "mean_action": s.mean_action}

    def observe(self, oc: PPOConfig, start, reward_fn, name: str, log_name: str | None = None):
        """PPO from ``start``'s clone on ``reward_fn``: (curve, final policy on the clone's normalisation)."""
        curve, final, out, t0 = [], None, self.metrics(log_name or name), time.perf_counter()
        for u in train_from_clone(start, oc, reward_fn):
            k = u.policy_index + 1
            final = PolicySnapshot(u.after.actor, start.obs_mean, start.obs_var, start.obs_count)
            s = {"sampled": math.nan, "mean_action": math.nan}
            if k % 10 == 0 or k == oc.num_updates:
                # Both returns with the std: tells narrowing onto the clone's mean apart from a mean
                # action that gets better.
                s = self.score(final)
                curve.append({"update": k, "return": s["sampled"], "mean_action_return": s["mean_action"],
                              "ln_std": float(u.after.actor["log_std"].mean())})  # fmt: skip
            out.write(**ppo_row(u, return_mean=s["sampled"], mean_action_return=s["mean_action"]))
            self.progress(f"{name} update {k}/{oc.num_updates}: {u.steps_per_second:.0f} steps/s, "
                          f"ETA {eta_s(k, oc.num_updates, time.perf_counter() - t0):.0f} s")  # fmt: skip
        out.close()
        return curve, final


def observer_config(cfg: ExperimentConfig) -> PPOConfig:
    """Every PPO arm's settings: the observer's (or the learner's, seed + 1) with the arms' budget."""
    if cfg.observer is not None:
        return replace(cfg.observer, num_updates=cfg.observer_updates, anneal_updates=0, **cfg.observer_ppo)
    return replace(cfg.learner, num_updates=cfg.observer_updates, anneal_updates=0, seed=cfg.learner.seed + 1,
                   **cfg.observer_ppo)  # fmt: skip


def _checked_learner(cfg: ExperimentConfig, learner: LearnerRun | None, progress) -> LearnerRun:
    if cfg.oracle and cfg.algorithm1.clip_obs != cfg.learner.clip_obs:
        raise ValueError(f"oracle: Algorithm 1's clip_obs ({cfg.algorithm1.clip_obs}) must be the learner's "
                         f"({cfg.learner.clip_obs}) to run its policies as they ran")  # fmt: skip
    if learner is None:
        return run_learner(cfg, progress)
    if learner.key != learner_key(cfg):
        raise ValueError("the learner run given is another experiment's")
    missing = sorted((set(cfg.observed) | set(heldout_policies(cfg))) - set(learner.snaps))
    if missing:
        raise ValueError(f"the learner run given did not keep updates {missing}")
    return learner


def _fit_rewards(run: _Seed, observed: list[Trajectory]) -> tuple[dict, dict]:
    """Algorithm 1's model (``lfl``) and the other learned rewards' models by arm, and T-REX's fit."""
    cfg = run.cfg
    t0 = time.perf_counter()
    model = fit_reward(observed, cfg.algorithm1, progress=run.fit_progress("Algorithm 1"))
    run.phases["algorithm1"] = time.perf_counter() - t0
    run.fit_row("algorithm1", model, run.phases["algorithm1"])
    models = {"lfl": model}
    if "clone_reward" in cfg.arms:
        models["clone_reward"] = clone_reward_model(model, observed, cfg.algorithm1.alpha_m,
                                                    cfg.algorithm1.absorbing_quantile)  # fmt: skip
    trex_info = {}
    if "trex_time" in cfg.arms:
        t0 = time.perf_counter()
        models["trex_time"] = fit_trex(observed, cfg.trex, clone=(model.cloned_policy, model.norm),
                                       progress=run.fit_progress("T-REX"))  # fmt: skip
        run.phases["trex"] = time.perf_counter() - t0
        run.fit_row("trex", models["trex_time"], run.phases["trex"])
        trex_info = {"losses": models["trex_time"].losses, "seconds": run.phases["trex"]}
        run.progress(f"T-REX in {run.phases['trex']:.1f} s: held-out preference accuracy "
                     f"{models['trex_time'].losses['held_out_accuracy']:.3f}")  # fmt: skip
    return models, trex_info


def _oracle(run: _Seed, oc: PPOConfig, observed: list[Trajectory], snaps: dict, scores: dict) -> dict:
    """Algorithm 1 given the learner's real policies, and the observer on its reward."""
    t0 = time.perf_counter()
    true_model = fit_reward(observed, run.cfg.algorithm1, policies={k: s.actor for k, s in snaps.items()},
                            progress=run.fit_progress("oracle Algorithm 1"))  # fmt: skip
    run.fit_row("algorithm1_oracle", true_model, time.perf_counter() - t0)
    o_curve, _ = run.observe(oc, true_model, reward_function(true_model), "oracle observer", "oracle")
    run.phases["oracle"] = time.perf_counter() - t0
    o = {"sampled": o_curve[-1]["return"], "mean_action": o_curve[-1]["mean_action_return"]}
    normalized = {m: normalized_score(o[m], scores["learner_first"][m], scores["learner_last"][m]) for m in MODES}
    return {"oracle": {"scores": o, "curve": o_curve, "alg1_seconds": sum(true_model.seconds.values()),
                       "normalized": normalized, "kl": true_model.kl_per_update}}  # fmt: skip


def _run_arms(run: _Seed, oc: PPOConfig, models: dict, rewards: dict, scores: dict) -> tuple[dict, dict]:
    """Every PPO arm of ``run.cfg`` from the clone on its reward (the lfl model's where the arm has
    none of its own): the curves and final policies by arm; each final score goes into ``scores``."""
    curves, finals = {}, {}
    for arm in run.cfg.arms:
        t0 = time.perf_counter()
        curves[arm], finals[arm] = run.observe(oc, models.get(arm, models["lfl"]), rewards[arm], arm)
        run.phases[arm] = time.perf_counter() - t0
        c = curves[arm][-1]
        scores[arm] = {"sampled": c["return"], "mean_action": c["mean_action_return"]}
        run.progress(f"{arm}: sampled {c['return']:.1f}, mean action {c['mean_action_return']:.1f} "
                     f"in {run.phases[arm]:.0f} s")  # fmt: skip
    return curves, finals


def run_experiment(cfg: ExperimentConfig, progress=log.info, learner: LearnerRun | None = None,
                   metrics_dir: Path | None = None) -> dict:  # fmt: skip
    """One seed: every arm's true return in both modes, normalised against the learner's first and
    last observed policies in the same mode, the learned rewards' correlations and wall time per phase.
    ``learner``: a finished run of this experiment's learner (else it is run here).
    ``metrics_dir``: where the run's metrics go as CSV (core.metrics; appended to): learner.csv and
    one <arm>.csv per PPO arm (a row per update: losses, KL, entropy, rate, the true returns where
    scored), algorithm1.csv (a row per fit: each phase's losses and seconds, the held-out NLL of the
    policy and clone fits), trex.csv, and with ``oracle`` algorithm1_oracle.csv and oracle.csv."""
    lc = learner_config(cfg)
    heldout = heldout_policies(cfg)
    learner = _checked_learner(cfg, learner, progress)
    run = _Seed(cfg, lc, progress, metrics_dir, phases={"learner": learner.seconds})
    run.write_rows("learner", learner.metrics)
    observed = [learner.trajectories[k] for k in cfg.observed]
    snaps = learner.snaps

    t0 = time.perf_counter()
    first, last = snaps[min(cfg.observed)], snaps[max(cfg.observed)]
    scores = {"learner_first": run.score(first), "learner_last": run.score(last)}
    run.phases["evaluation"] = time.perf_counter() - t0
    obs_snaps = [snaps[k] for k in cfg.observed]
    kl_true = [snapshot_kl(p, q, t.next_observations, lc.hidden, lc.clip_obs)
               for p, q, t in zip(obs_snaps[:-1], obs_snaps[1:], observed[:-1], strict=True)]  # fmt: skip

    models, trex_info = _fit_rewards(run, observed)
    model = models["lfl"]
    scores["bc"] = run.score(PolicySnapshot(model.cloned_policy, model.obs_mean, model.obs_var, model.obs_count))
    progress(f"Algorithm 1 in {run.phases['algorithm1']:.1f} s; learner first "
             f"{scores['learner_first']['sampled']:.1f}, last {scores['learner_last']['sampled']:.1f}, "
             f"BC {scores['bc']['sampled']:.1f}")  # fmt: skip
    rewards = {a: reward_function(m) for a, m in models.items()}
    rewards |= {"zero_reward": zero_reward, "true_reward": None}

    oc = observer_config(cfg)
    curves, finals = _run_arms(run, oc, models, rewards, scores)
    normalized = {a: {m: normalized_score(s[m], scores["learner_first"][m], scores["learner_last"][m]) for m in MODES}
                  for a, s in scores.items() if a != "learner_first"}  # fmt: skip

    t0 = time.perf_counter()
    learned = {a: rewards[a] for a in ("lfl", "trex_time") if a in rewards}
    corr = reward_correlations(cfg, lc, {**{f"learner_{k}": snaps[k] for k in heldout},
                                         "learner_first": first, "learner_last": last}, finals, learned)  # fmt: skip
    run.phases["correlation"] = time.perf_counter() - t0
    oracle = _oracle(run, oc, observed, snaps, scores) if cfg.oracle else {}
    return {
        "seed": cfg.learner.seed,
        "scores": scores,  # true returns: learner_first and every arm, {"sampled", "mean_action"}
        "normalized": normalized,
        "curves": curves,
        "reward_corr": corr,
        "trex": trex_info,
        "alg1_seconds": run.phases["algorithm1"],
        "alg1_phase_seconds": model.seconds,
        "absorbing_reward": model.architecture["absorbing_reward"],
        "phase_seconds": run.phases,
        "kl_true": kl_true,  # KL(pi_k || pi_k+1) of the learner's real consecutive observed policies
        "kl_fitted": model.kl_per_update,  # the same, as Algorithm 1's fitted policies have it
        "heldout_policies": heldout,
        # The PPO settings as run (cfg.learner is the base both derive from: its num_updates and
        # anneal_updates are replaced by the observed window and learner_run_updates).
        "learner_ppo": asdict(lc),
        "observer_ppo": asdict(oc),
        **oracle,
    }


def reward_correlations(cfg: ExperimentConfig, lc: PPOConfig, learner: dict[str, PolicySnapshot],
                        arms: dict[str, PolicySnapshot], rewards: dict) -> dict:  # fmt: skip
    """Pearson correlation of each learned reward's segment return with the true one: over segments
    of every source pooled ("all", and "all_per_step" on returns per step, which takes out what the
    segments' lengths alone explain), of the learner's policies only ("learner": the held-out and
    the first and last observed) and of the reward's own observer's final rollouts ("own")."""
    sources = {**learner, **{f"arm_{a}": s for a, s in arms.items()}}
    episodes = {}
    for i, (name, snap) in enumerate(sources.items()):
        _, episodes[name] = run_episodes(snap.actor, snap.norm, lc.env_id,
                                         cfg.corr_episodes, cfg.corr_seed + 100 * i, lc.hidden, lc.clip_obs,
                                         record=True)  # fmt: skip

    def corr(names: list[str], fn, seed: int, per_step: bool = False) -> float:
        eps = [e for nm in names for e in episodes[nm]]
        segs = draw_segments(eps, cfg.corr_segments, cfg.corr_min, cfg.corr_max, np.random.default_rng(seed))
        return return_correlation(eps, segs, fn, per_step=per_step)

    out = {}
    for name, fn in rewards.items():
        out[name] = {"all": corr(list(sources), fn, cfg.corr_seed), "learner": corr(list(learner), fn, cfg.corr_seed),
                     "all_per_step": corr(list(sources), fn, cfg.corr_seed, per_step=True)}  # fmt: skip
        if f"arm_{name}" in sources:  # one policy: its segments differ mostly in length, hence per step too
            out[name]["own"] = corr([f"arm_{name}"], fn, cfg.corr_seed)
            out[name]["own_per_step"] = corr([f"arm_{name}"], fn, cfg.corr_seed, per_step=True)
    return out


def snapshot_kl(p: PolicySnapshot, q: PolicySnapshot, obs: np.ndarray, hidden: int, clip: float) -> float:
    """Mean over obs of KL(p(.|s) || q(.|s)), each policy with its own normalisation."""
    dists = []
    for snap in (p, q):
        actor = load_actor(snap.actor, obs.shape[1], snap.actor["log_std"].shape[0], hidden)
        with torch.no_grad():
            dists.append(actor.dist(torch.as_tensor(snap.norm.normalize(obs, clip))))
    return float(torch.distributions.kl_divergence(*dists).sum(-1).mean())


def experiment_from_params(path: str | Path, seed: int | None = None, overrides: dict | None = None,
                           oracle: bool = False, arms: tuple[str, ...] = PPO_ARMS) -> ExperimentConfig:  # fmt: skip
    """The experiment of a params file: the learner section's PPO and observed window (publish_from,
    publish_every, num_updates, anneal_updates as the planned run), the observer section's
    Algorithm 1 (neural_*) and T-REX (trex_*), the observer_policy section's PPO. ``seed`` shifts the
    learner's, the observer's, Algorithm 1's and T-REX's seeds by the same amount from the file's.
    ``overrides``: {"section.key": value}, applied as if written in the file."""
    from lfl_nodes.bench.params import read_sections
    from lfl_nodes.nodes.learner import LearnerNodeConfig  # nodes import rclpy: only when asked
    from lfl_nodes.nodes.params import ParamsFileError, build_config

    sections = read_sections(path, overrides)
    build = build_config
    learner, node = build(PPOConfig, sections["learner"]), build(LearnerNodeConfig, sections["learner"])
    observer = build(PPOConfig, sections["observer_policy"])
    alg1 = build(Algorithm1Config, sections["observer"], prefix="neural_")
    trex = build(TrexConfig, sections["observer"], prefix="trex_")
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
        trex=replace(trex, seed=trex.seed + shift),
        observer_updates=observer.num_updates,
        learner_run_updates=learner.anneal_updates,
        eval_episodes=node.eval_episodes,
        eval_seed=node.eval_seed,
        oracle=oracle,
        observer=replace(observer, seed=observer.seed + shift),
        arms=tuple(arms),
    )
