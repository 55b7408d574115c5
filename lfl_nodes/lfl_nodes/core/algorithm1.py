"""Algorithm 1 with neural networks (spec sec. 3): trajectories of K + 1 consecutive policies in,
a reward model and the cloned last policy out.

1. policies: pi_k fitted to D_k by maximum likelihood + lambda * entropy, one Gaussian 64-64 tanh
   network per k (the learner's own policy class, on observations normalised with the statistics
   that policy ran with). All K + 1 are trained at once as one batched network: each member has
   its own weights (no aliasing: the authors' code saved K references to one tensor set).
   ``policy_model="drift"``: one network pi(a | s, t) on all D_k instead, policy k = its value at t_k.
   ``fit_reward(policies=...)``: the learner's real policies instead (a reference, not an observer).
2. divergences rho_k(s') = KL(pi_k(.|s') || pi_{k+1}(.|s')): closed form between the fitted
   Gaussians by default; ``kl_target="one_sample"`` regresses a 128-tanh network on
   ln pi_k(a|s) - ln pi_{k+1}(a|s) over D_k, as the paper does where densities are unknown.
3. reward initialisation: r_phi(s, a) = ln pi_phi(a|s), pi_phi fitted by likelihood on D_K
   (or on the last ``clone_window``; with the drift model, pi_phi is its policy K).
4. consistency: minimise over phi and one shaping network f_psi_k per improvement
     sum_k mean_{(s,a,s') in D_k} (alpha_m [ln pi_{k+1}(a|s) + gamma rho_k(s')] - r_phi(s,a)
                                    - f_k(s) + gamma f_k(s'))^2,
   with rho_k(s') and f_k(s') taken as 0 where s' is terminal (absorbing). ``beta_m`` > 0: the
   target of a trust-region learner instead (see the field).
Shapes are asserted at each step (the authors' code broadcast (B,) against (B, 1)).
Steps 1 and 3 fit with core.policy_fits, step 2 is core.improvements, the result is a
core.reward_model.RewardNet.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import torch

from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.improvements import improvement_targets
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.observed import Observed, observe
from lfl_nodes.core.policy import resolve_device
from lfl_nodes.core.policy_fits import (
    BatchedGaussian,
    DriftGaussian,
    FitCancelled,
    FitStep,
    Progress,
    StepTracker,
    StopCheck,
    fit_policies,
)
from lfl_nodes.core.reward_model import MAX_WIDTH, RewardFunction, RewardModelResult, RewardNet, TrexNet
from lfl_nodes.core.shaping import fit_consistency
from lfl_nodes.core.trajectory import Trajectory

PROGRESS_S = 5.0  # seconds between progress reports while a phase runs
_NEXT = {"policies": "divergences", "divergences": "reward_init", "reward_init": "consistency"}

# The fit's results, networks and progress types, importable from here too.
__all__ = ["Algorithm1Config", "BatchedGaussian", "DriftGaussian", "FitCancelled", "FitStep", "Progress",
           "RewardFunction", "RewardModelResult", "StopCheck", "clone_policy", "fit_policies",
           "fit_reward"]  # fmt: skip


@dataclass
class Algorithm1Config:
    """Neural Algorithm 1 settings; defaults are the paper's (sec. 6.2)."""

    alpha_m: float = 0.7  # the observer's model temperature
    # The learner model's trust-region weight (0 = the paper's soft-greedy step). A learner that
    # keeps each step near its last policy (PPO, TRPO, mirror descent) is modelled as
    # pi_{k+1} = argmax E[Q_k] + alpha_m H - beta_m KL(. || pi_k), which inverts (as Theorem 1) to
    # (alpha_m + beta_m)[ln pi_{k+1}(a|s) + gamma rho_k(s')] - beta_m ln pi_k(a|s) up to shaping.
    # With Gaussians of one std that reward peaks beta_m / alpha_m updates ahead of pi_{k+1}'s
    # mean, where the paper's peaks at it.
    beta_m: float = 0.0
    gamma: float = 0.99  # discount of the soft MDP the learner is modelled in
    learning_rate: float = 1e-3  # Adam, full batches
    entropy_coef: float = 0.01  # lambda of the policy fits
    policy_steps: int = 1000  # the paper's text (its code: 3000)
    # How the K + 1 policies of step 1 are modelled. "independent": one network per D_k (the
    # paper). "drift": one network pi(a | s, t_k) fitted on all D_k at once, t_k = k / K - 1/2 an
    # extra input and ln std linear in t_k, so that policy k is that network at t_k. PPO steps
    # that 2048 pairs cannot tell apart (HalfCheetah: KL 0.0025 per update, independent fits
    # differ by 0.3) still add up to a drift the pooled data does resolve (KL(pi_30 || pi_40) =
    # 0.18). The clone (pi_phi) is then the drift model at t_K: step 3's separate fit is skipped,
    # so clone_window, clone_pool_init and reward_init_steps do not apply.
    policy_model: str = "independent"
    # Step 1's std: "fixed" (state-independent, the PPO actor's class) or "state" (ln std(s) from a
    # second head of the mean network), so that the improvement targets ln pi_{k+1}(a|s) and rho_k(s')
    # can say where the learner grew surer. pi_phi (the reward's initialisation and the clone) stays
    # fixed-std: with drift it is the fixed-std drift fit's last policy, fitted first from the same
    # seed, so that only the targets change.
    policy_std: str = "fixed"
    holdout: float = 0.1  # fraction of each D_k held out to stop the policy fits early (0 = off)
    eval_every: int = 25  # steps between held-out checks
    patience: int = 10  # stop a fit after this many checks without a better held-out likelihood (0 = never)
    kl_target: str = "closed_form"  # closed_form | one_sample
    kl_steps: int = 100  # one_sample regression steps
    reward_init_steps: int = 3000  # steps of the clone / reward-initialisation fit (step 3)
    # Trajectories pooled for pi_phi (the reward initialisation and the cloned policy): the last
    # clone_window ones, 0 = all K + 1. The paper fits D_K alone (1); on HalfCheetah 2048 noisy pairs
    # give a clone far below the learner (38 vs 386 true return at paper size), and pooling the 11
    # consecutive policies' data gives 244: they differ by small PPO steps.
    clone_window: int = 1
    # Start pi_phi from a fit on all K + 1 trajectories, then fine-tune it on the last clone_window
    # (held-out early stopping as everywhere): the pooled fit is a prior centred on the window's
    # average policy, and a learner that is still improving is ahead of that average.
    clone_pool_init: bool = False
    consistency_steps: int = 1000  # Adam steps of the consistency fit (step 4)
    # Weight of a time-order ranking term in step 4 (0 = off, the paper's fit). The consistency
    # targets fix r_phi only up to shaping, pair by pair, on the learner's own (s, a); PPO sums r
    # along its own rollouts. The term is trex_time's Bradley-Terry loss on r_phi's summed rewards
    # over snippet pairs of the observed policies (the later policy's preferred), so that whole
    # snippets of later policies earn more, as the learner's progress says they should.
    rank_weight: float = 0.0
    rank_snippet_steps: int = 50  # steps per ranking snippet (shorter where an episode is shorter)
    rank_pairs: int = 64  # snippet pairs in each step's ranking term (drawn from 4000 made once)
    policy_hidden: int = 64  # like the PPO actor
    shaping_hidden: int = 128  # one tanh layer, for psi and rho
    # Hidden units of a state term c(s) added to r = ln pi_phi(a|s) (0 = the paper's pure
    # log-density). With a state-independent std, max_a ln pi_phi(a|s) is the same in every
    # state, so the paper's reward cannot say which states are better; Theorem 2's r_bar can
    # (its KL term depends on s). c starts at 0, so the initialisation is still ln pi_phi.
    state_head: int = 0
    # What the reward sees. "state_action": the paper's r_phi(s, a), initialised at ln pi_phi (step
    # 3). "state": sec. 4.3's state-only recovery, a tanh MLP R(s) (two layers of policy_hidden,
    # starting at 0) fitted by the same consistency step; under deterministic dynamics R equals the
    # true reward up to a constant. It cannot reward acting like the clone, only reaching states.
    reward_input: str = "state_action"
    # Publish r_phi minus its initialisation ln pi_phi: only what the consistency step (inverting the
    # improvements) changed, without the clone's log-density, whose maximiser is the clone's mean.
    # Off: the paper's reward.
    residual: bool = False
    # With residual: subtract this times ln pi_phi (1: what step 4 changed; alpha_m: r_phi less the
    # soft policy alpha_m ln pi_phi that the inversion assumes, what it adds beyond step 3).
    residual_scale: float = 1.0
    # Episodic tasks (Hopper): termination leads to an absorbing state whose reward the paper fixes
    # at 0, while the recovered reward's level is arbitrary (a constant moves into the shaping),
    # so a negative level makes falling the best plan. With q in [0, 1], the absorbing state's
    # reward is the q-quantile of r over the observed pairs (DAC-style absorbing state; -1 = off).
    absorbing_quantile: float = -1.0
    clip_obs: float = 10.0  # normalised observations are clipped to +-clip_obs
    seed: int = 0  # seeds the networks, held-out draws and batches
    # Pairs per observed policy in one Adam step (0 = every pair). The paper: full batches of 2048.
    # Data beyond it is sampled (with replacement) each step, so a fit's time stops growing with the
    # pairs per policy (all 32 of the learner's envs: 65,536); at or above the data size, the full
    # batch is used exactly as with 0.
    batch_pairs: int = 2048
    # Where the fits run: auto (cuda when torch sees one), cpu or cuda. The data is moved there
    # once; the results come back on the CPU. The random draws (init, held-out pairs, batches) are
    # made on the CPU, so a cuda fit starts from the same networks and data as a cpu one.
    device: str = "cpu"
    # Refuse a fit that would need more than about this (MiB) before anything is padded: step 1
    # pads every policy to the longest trajectory, so one long policy multiplies the whole fit.
    max_fit_mib: int = 8192

    def __post_init__(self):
        resolve_device(self.device)  # validates the name (and that cuda exists if asked for)
        if not self.alpha_m > 0 or not 0 <= self.gamma < 1:
            raise ValueError(f"alpha_m must be > 0 and gamma in [0, 1), got {self.alpha_m}, {self.gamma}")
        if not 0 <= self.holdout < 1 or self.learning_rate <= 0:
            raise ValueError(
                f"holdout must be in [0, 1) and learning_rate > 0, got {self.holdout}, {self.learning_rate}"
            )
        for name in ("policy_steps", "kl_steps", "reward_init_steps", "consistency_steps", "patience", "state_head",
                     "rank_snippet_steps", "rank_pairs"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_every < 1 or self.policy_hidden < 1 or self.shaping_hidden < 1 or self.clip_obs <= 0:
            raise ValueError("eval_every, policy_hidden and shaping_hidden must be >= 1 and clip_obs > 0")
        if self.batch_pairs < 0:
            raise ValueError(f"batch_pairs must be >= 0, got {self.batch_pairs}")
        check_range(self, "learning_rate clip_obs", above=0)  # the tests above let NaN through
        check_range(self, "policy_hidden state_head", high=MAX_WIDTH)  # wider: a model every observer refuses
        check_range(self, "entropy_coef clone_window seed beta_m rank_weight", 0)
        check_range(self, "rank_snippet_steps rank_pairs", 1)
        check_range(self, "absorbing_quantile", high=1)  # < 0: off
        check_range(self, "max_fit_mib", 1)
        check_range(self, "residual_scale", high=10, above=0)
        # Checked here, not at fit time: an observer node learns of a bad value when it starts,
        # not after it has waited for K + 1 policies.
        if self.kl_target not in ("closed_form", "one_sample"):
            raise ValueError(f"kl_target must be closed_form or one_sample, got {self.kl_target!r}")
        if self.policy_std not in ("fixed", "state"):
            raise ValueError(f"policy_std must be fixed or state, got {self.policy_std!r}")
        if self.policy_model not in ("independent", "drift"):
            raise ValueError(f"policy_model must be independent or drift, got {self.policy_model!r}")
        if self.reward_input not in ("state_action", "state"):
            raise ValueError(f"reward_input must be state_action or state, got {self.reward_input!r}")
        if self.reward_input == "state" and (self.state_head or self.residual):
            raise ValueError("state_head and residual act on ln pi_phi, which reward_input=state has not")
        if self.policy_model == "drift" and self.clone_pool_init:
            raise ValueError("clone_pool_init does not apply to policy_model=drift (its clone is the drift "
                             "model's last policy)")  # fmt: skip


class _PhaseClock:
    """Times Algorithm 1's four phases and tells ``progress`` as each ends and about every
    PROGRESS_S seconds while one runs. Called every 25 steps by every fit loop (as its
    ``should_stop``): True when the caller's ``should_stop`` is."""

    def __init__(self, progress: Progress, caller_stop: StopCheck):
        self.progress, self.caller_stop = progress, caller_stop
        self.seconds: dict[str, float] = {}
        self.phase = "policies"
        self.t0 = self.told = time.perf_counter()
        self.at_step = StepTracker()  # told by every fit loop where it is (policy_fits.check_stop)

    def done(self, name: str) -> None:
        self.seconds[name] = time.perf_counter() - self.t0
        if self.progress is not None:
            self.progress(name, self.seconds[name], True, None)
        self.t0, self.phase = time.perf_counter(), _NEXT.get(name, "")
        self.at_step.at = None

    def __call__(self) -> bool:
        now = time.perf_counter()
        if self.progress is not None and now - self.told >= PROGRESS_S:
            self.told = now
            self.progress(self.phase, now - self.t0, False, self.at_step.now())
        return bool(self.caller_stop is not None and self.caller_stop())


def _architecture(cfg: Algorithm1Config, d: int, a_dim: int, hidden: int, K: int, absorbing: float,
                  given: bool) -> dict:  # fmt: skip
    """The checkpoint header's description of the fitted reward (reward_model.py rebuilds it)."""
    state_only = cfg.reward_input == "state"
    return {"kind": "state_mlp" if state_only else "gaussian_log_density", "obs_dim": d, "act_dim": a_dim,
            "hidden": cfg.policy_hidden if state_only else hidden, **({"ensemble": 1} if state_only else {}),
            "alpha_m": cfg.alpha_m, "gamma": cfg.gamma, "clip_obs": cfg.clip_obs, "improvements": K,
            "kl_target": cfg.kl_target, "policy_model": "given" if given else cfg.policy_model,
            "state_head": cfg.state_head, "residual": cfg.residual, "absorbing_reward": absorbing,
            **({"residual_scale": cfg.residual_scale} if cfg.residual else {})}  # fmt: skip


def _continuous_window(trajectories: list[Trajectory]) -> list[Trajectory]:
    """The trajectories in policy order, checked: 2 or more, continuous, one obs and action size."""
    if len(trajectories) < 2:
        raise ValueError(f"need trajectories of at least 2 policies, got {len(trajectories)}")
    trajectories = sorted(trajectories, key=lambda t: t.policy_index)
    d, a_dim = trajectories[0].obs_dim, trajectories[0].act_dim
    if any((t.obs_dim, t.act_dim) != (d, a_dim) for t in trajectories):
        raise ValueError("all trajectories need the same obs_dim and act_dim")
    if any(t.num_states or t.num_actions for t in trajectories):
        raise ValueError("discrete trajectories: use algorithm1_tabular")
    return trajectories


def _absorbing_reward(reward: RewardNet | TrexNet, obs: Observed, s_last: torch.Tensor, quantile: float) -> float:
    """The reward an absorbing state gets: ``quantile`` of r over the observed steps (0.0 when < 0)."""
    if quantile < 0:
        return 0.0
    K, mk = obs.K, obs.mask[: obs.K]
    with torch.no_grad():
        r = reward(s_last.reshape(1, -1, s_last.shape[-1]), obs.acts[:K].reshape(1, -1, obs.acts.shape[-1]))
    return float(torch.quantile(r.reshape(K, -1)[mk > 0], min(quantile, 1.0)))


def fit_reward(trajectories: list[Trajectory], cfg: Algorithm1Config, should_stop: StopCheck = None,
               policies: dict[int, dict[str, torch.Tensor]] | None = None,
               progress: Progress = None) -> RewardModelResult:  # fmt: skip
    """Algorithm 1 on K + 1 >= 2 consecutive-policy trajectories (continuous actions).
    ``should_stop`` is polled every 25 steps of the policy, reward-initialisation and consistency
    fits (not the short one-sample KL regression); True raises FitCancelled.
    ``policies``: the learner's real policies (``ppo.GaussianActor`` state dicts by policy index, one
    per trajectory) in place of step 1's fits, and the last of them as pi_phi: a reference that says
    what estimating both from one trajectory per policy costs. No observer has them. They must have
    run on observations clipped at ``cfg.clip_obs``, as the trajectories' statistics are applied here.
    ``progress(phase, seconds, done, at)`` is called as each of the four phases ends (done True, at
    None) and about every PROGRESS_S seconds while one runs (done False, seconds so far, ``at`` the
    running fit's step of its total and ETA: a policy_fits.FitStep)."""
    trajectories = _continuous_window(trajectories)
    d, a_dim = trajectories[0].obs_dim, trajectories[0].act_dim
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    clock = _PhaseClock(progress, should_stop)
    should_stop = clock  # every fit loop polls it
    obs = observe(trajectories, cfg, device, given=policies is not None)
    pols, hidden, from_step1, info = _step1_policies(obs, _fixed_std(cfg), should_stop, policies)
    fit_losses = {f"policies_{k}": v for k, v in info.items()}
    clone_source = pols
    if cfg.policy_std == "state" and policies is None:
        # Fitted after the fixed-std policies (the clone's source; independent: their RNG draws
        # keep step 3's clone the baseline's), the global RNG put back after them: the variant
        # differs from the fixed-std fit in its targets alone.
        rng = torch.get_rng_state()
        pols, _, _, info = _step1_policies(obs, cfg, should_stop, None)
        torch.set_rng_state(rng)
        fit_losses.update({f"policies_state_std_{k}": v for k, v in info.items()})
    clock.done("policies")
    target, rho_next = improvement_targets(obs, pols, cfg)
    clock.done("divergences")
    density = pols_member(clone_source, obs.K, hidden) if from_step1 else _step3_clone(obs, cfg, hidden, should_stop)
    fit_losses.update({f"clone_{k}": v for k, v in getattr(density, "fit_info", {}).items()})
    if cfg.reward_input == "state":
        reward = TrexNet(1, d, cfg.policy_hidden, out_std=0.0).to(device)  # R(s) = 0 at the start
    else:
        reward = RewardNet(1, d, a_dim, hidden, cfg.state_head, density).to(device)
    cloned = density.member_state(0)  # pi_phi: the behaviour-cloned last policy, before step 4
    init_density = {k: v.detach().clone() for k, v in density.state_dict().items()}
    clock.done("reward_init")
    s_last = obs.normalized("observations", lambda k: obs.norms[-1], last=obs.K)
    final, rank_loss = fit_consistency(obs, s_last, target, reward, cfg, should_stop)
    if cfg.rank_weight > 0:
        fit_losses["rank"] = rank_loss
    if cfg.residual:
        fitted = reward
        reward = RewardNet(1, d, a_dim, hidden, cfg.state_head, residual=True, residual_scale=cfg.residual_scale)
        reward = reward.to(device)
        reward.load_state_dict({**fitted.state_dict(), **{f"base.{k}": v for k, v in init_density.items()}})
    clock.done("consistency")
    K, mk = obs.K, obs.mask[: obs.K]
    absorbing = _absorbing_reward(reward, obs, s_last, cfg.absorbing_quantile)
    last = obs.norms[-1]
    return RewardModelResult(
        reward_state={k: v.detach().cpu().clone() for k, v in reward.state_dict().items()},
        architecture=_architecture(cfg, d, a_dim, hidden, K, absorbing, given=policies is not None),
        cloned_policy={k: v.cpu() for k, v in cloned.items()},
        obs_mean=last.mean.copy(),
        obs_var=last.var.copy(),
        obs_count=float(last.count),
        policy_indices=[int(t.policy_index) for t in trajectories],
        losses={"consistency": final / K, **fit_losses},
        seconds=clock.seconds,
        kl_per_update=((rho_next * mk).sum(1) / mk.sum(1)).tolist(),
    )


def clone_policy(trajectories: list[Trajectory], cfg: Algorithm1Config, should_stop: StopCheck = None
                 ) -> tuple[dict[str, torch.Tensor], RunningMeanStd]:  # fmt: skip
    """pi_phi alone, fitted as fit_reward fits it (step 1's drift model at t_K, or step 3, whose
    initial weights then differ from fit_reward's): the cloned-policy state (ppo.GaussianActor)
    and the normalisation it acts on (the last policy's)."""
    trajectories = sorted(trajectories, key=lambda t: t.policy_index)
    torch.manual_seed(cfg.seed)
    obs = observe(trajectories, cfg, resolve_device(cfg.device))
    if cfg.policy_model == "drift":
        pols, hidden, _, _ = _step1_policies(obs, _fixed_std(cfg), should_stop, None)
        density = pols_member(pols, obs.K, hidden)
    else:
        density = _step3_clone(obs, cfg, cfg.policy_hidden, should_stop)
    return {k: v.cpu() for k, v in density.member_state(0).items()}, obs.norms[-1]


def _fixed_std(cfg: Algorithm1Config) -> Algorithm1Config:
    """cfg with step 1's std state-independent: the fit that pi_phi comes from."""
    return cfg if cfg.policy_std == "fixed" else replace(cfg, policy_std="fixed")


def pols_member(pols: BatchedGaussian, j: int, hidden: int) -> BatchedGaussian:
    """Member j of ``pols`` as a one-member network (pi_phi when step 1 already fitted it)."""
    W0 = pols.mean.W[0]
    out = BatchedGaussian(1, W0.shape[1], pols.log_std.shape[-1], hidden).to(W0.device)
    out.load_state_dict({k: v[j : j + 1] for k, v in pols.state_dict().items()})
    return out


def _step1_policies(obs: Observed, cfg: Algorithm1Config, should_stop: StopCheck, policies) -> tuple:
    """(pi_0 .. pi_K as one batched network, hidden units, whether its pi_K is also pi_phi, what the
    fit reached: held-out NLL and steps)."""
    K, dev = obs.K, obs.device
    d, a_dim = obs.own_obs.shape[-1], obs.acts.shape[-1]
    if policies is not None:
        index = [t.policy_index for t in obs.trajectories]
        missing = [k for k in index if k not in policies]
        if missing:
            raise ValueError(f"policies has no policy for trajectories {missing}")
        pols = BatchedGaussian.from_actors([policies[k] for k in index], names=index)
        if (pols.mean.W[0].shape[1], pols.log_std.shape[-1]) != (d, a_dim):
            raise ValueError(f"policies are for obs_dim {pols.mean.W[0].shape[1]}, act_dim {pols.log_std.shape[-1]}; "
                             f"the trajectories have {d}, {a_dim}")  # fmt: skip
        return pols.to(dev), pols.mean.W[0].shape[2], True, {}
    if cfg.policy_model == "drift":
        times = [k / K - 0.5 for k in range(K + 1)]
        t_col = torch.tensor(times, device=dev).view(-1, 1, 1).expand(-1, obs.own_obs.shape[1], 1)
        x = torch.cat([obs.own_obs, t_col], -1).reshape(1, -1, d + 1)
        drift = DriftGaussian(d, a_dim, cfg.policy_hidden, cfg.policy_std == "state").to(dev)
        fit_policies(x, obs.acts.reshape(1, -1, a_dim), obs.mask.reshape(1, -1), cfg, should_stop, model=drift,
                     batch=cfg.batch_pairs * (K + 1))  # fmt: skip
        return drift.members(times), cfg.policy_hidden, True, drift.fit_info
    model = (
        BatchedGaussian(K + 1, d, a_dim, cfg.policy_hidden, state_std=True).to(dev)
        if cfg.policy_std == "state"
        else None
    )
    pols = fit_policies(obs.own_obs, obs.acts, obs.mask, cfg, should_stop, batch=cfg.batch_pairs, model=model)
    return pols, cfg.policy_hidden, False, pols.fit_info


def _step3_clone(obs: Observed, cfg: Algorithm1Config, hidden: int, should_stop: StopCheck) -> BatchedGaussian:
    """pi_phi fitted by likelihood on D_K, or on the last clone_window trajectories (each on its own
    policy's normalisation, as in step 1), optionally from a prior fitted on all of them."""
    K, own, acts, mask = obs.K, obs.own_obs, obs.acts, obs.mask
    w = K + 1 if cfg.clone_window <= 0 else min(cfg.clone_window, K + 1)
    obs_K, act_K, mask_K = (x[-w:].reshape(1, -1, x.shape[-1]) for x in (own, acts, mask[..., None]))
    init_cfg = Algorithm1Config(**{**cfg.__dict__, "policy_steps": cfg.reward_init_steps})
    prior, held_K = None, None
    if cfg.clone_pool_init and w < K + 1:
        # One held-out draw for both fits: the fine-tune must not be stopped on pairs the prior fitted.
        g = torch.Generator().manual_seed(cfg.seed)
        held = (torch.rand(mask.shape, generator=g) < cfg.holdout).float().to(obs.device)
        obs_p, act_p = (x.reshape(1, -1, x.shape[-1]) for x in (own, acts))
        prior = fit_policies(obs_p, act_p, mask.reshape(1, -1), init_cfg, should_stop, held=held.reshape(1, -1),
                             batch=cfg.batch_pairs * (K + 1))  # fmt: skip
        held_K = held[-w:].reshape(1, -1)
    return fit_policies(obs_K, act_K, mask_K[..., 0], init_cfg, should_stop, init=prior, held=held_K,
                        batch=cfg.batch_pairs * w)  # fmt: skip
