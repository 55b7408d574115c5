# Table 3 ablations on HalfCheetah: scripts/bench_ablations lfl_nodes/config/ablations/halfcheetah.yaml
# Each variant is mujoco_halfcheetah.yaml with `set` applied (as bench_lfl_mujoco --set) and runs the
# PPO arms `arms`; the baseline row is Table 3's own seeds. `base`: the settings a variant was
# measured on where the file has changed since (applied before `set`; its runs are the reference).
# `verdict`: what the measured rows decided (kept, lost, open). Results: docs/results/table3_ablations.md
params_file: lfl_nodes/config/mujoco_halfcheetah.yaml
seeds: 3
variants:
  state_head:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_state_head: 128}
    arms: [lfl]
    why: a state term c(s) in r, the part of Theorem 2's r_bar that can rank states (ln pi_phi with a
      state-independent std cannot)
  residual:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_residual: true}
    arms: [lfl]
    why: r_phi minus its initialisation ln pi_phi (what the consistency step changed), so that nothing
      pulls the observer onto the clone's mean
  soft_observer:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer_policy.soft_alpha: 0.7}
    arms: [lfl, clone_reward]
    why: the observer optimises the soft objective the reward was inverted under (r - alpha_m ln pi,
      alpha_m = 0.7), so narrowing the std no longer pays; clone_reward then holds the clone
  all_envs:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {learner.publish_envs: all}
    arms: [lfl, clone_reward]
    why: all 32 of the learner's envs per policy (65,536 pairs, 32x the data of env 0)
  all_envs_default:
    verdict: not adopted (lfl paired -0.01 [-0.12, +0.15] on the mean action, P(lfl > clone_reward) 0.44; below clone_reward sampled on every seed, 3 seeds)
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {learner.publish_envs: all}
    arms: [lfl, clone_reward]
    why: all_envs again on today's params file (the observer's reward scaling on), so that its verdict
      is one on the default; the row above is its reference on the older base
  window_20_40:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {learner.publish_from: 20}
    arms: [lfl, clone_reward]
    why: a longer window, policies 20..40 (21 policies, twice the pairs and improvements)
  residual_alpha:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_residual: true, observer.neural_residual_scale: 0.7}
    arms: [lfl]
    why: r_phi - alpha_m ln pi_phi (alpha_m = 0.7), the lfl reward less clone_reward's, so that the
      observer follows only what inverting the improvements added to step 3
  state_std:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_policy_std: state}
    arms: [lfl]
    why: step 1's policies with a state-dependent std (pi_phi unchanged), so that the improvement
      targets ln pi_{k+1}(a|s) and rho_k(s') can say in which states the learner grew surer
  trust_region_5:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_beta_m: 3.5}
    arms: [lfl]
    why: the learner modelled as a trust-region step (KL penalty beta_m = 3.5 to its last policy, as
      PPO keeps near it) instead of a soft-greedy one; the inverted reward then peaks beta_m / alpha_m
      = 5 updates ahead of the learner
  trust_region_10:
    verdict: lost
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer.neural_beta_m: 7.0}
    arms: [lfl]
    why: the same with beta_m = 7, a peak 10 updates (one observed window) ahead
  observer_norm_reward:
    verdict: kept, the params-file default
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {observer_policy.norm_reward: true}
    arms: [lfl, clone_reward]
    why: the observer's PPO scales its reward by the running std of the discounted return
      (VecNormalize's reward scaling, on in OpenAI baselines' MuJoCo PPO2 script). Unscaled, the
      observer's value loss on the lfl reward is 1,450-4,400 (the learner's 7-14) and the gradient
      norm is clipped over actor and critic together
  baseline_rerun:
    base: {observer_policy.norm_reward: false, observer.neural_rank_weight: 0.0}  # before reward scaling
    set: {}
    control: true
    arms: [lfl, clone_reward]
    why: the baseline's settings run again beside a variant measured on another machine. A seed's
      learner is the same run only on the same CPU (float rounding differs between CPU models), so
      a variant from another machine is compared with this row, not with the baseline's seeds
  frozen_std:
    verdict: lost
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {observer_policy.learn_std: false}
    arms: [lfl, clone_reward]
    why: the observer's PPO keeps the clone's std (ln std frozen), so that narrowing the action noise
      cannot pay and any sampled gain has to come from the mean action
  state_only:
    verdict: lost
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {observer.neural_reward_input: state}
    arms: [lfl]
    why: sec. 4.3's state-only recovery, R(s) in place of r_phi(s, a) in the consistency step (equal
      to the true reward up to a constant under deterministic dynamics). Like T-REX's reward it cannot
      pay for acting like the clone, only for the states reached; the clone is the baseline's
  spaced_window:
    verdict: lost
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {learner.publish_from: 20, learner.publish_every: 2}
    arms: [lfl, clone_reward]
    why: every 2nd policy of 20..40 (11 policies, as the baseline), so that each observed improvement
      is two of the learner's updates and its KL about twice the baseline's; the state_only and
      residual rows suggest the inverted reward is limited by how little one update changes
  critic_warmup:
    verdict: lost
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {observer_policy.critic_warmup: 3}
    arms: [lfl, clone_reward, true_reward]
    why: the observer's PPO fits its new critic alone for the first 3 of its 30 updates, the clone
      held (an untrained critic's first advantages are noise that the clone follows). Measured here
      first, where a seed costs 12 minutes, for Ant, where even the true reward gains under half of
      the learner's improvement in 30 updates from the clone
  rank_term:
    verdict: "kept, the first lever up on the mean action: lfl paired +0.07 [+0.00, +0.16] on 5 seeds, above clone_reward on every seed (IQM 0.96 against 0.93); sampled -0.12 [-0.36, +0.05]. The file's default since; Table 3's HalfCheetah row is run on it"
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {observer.neural_rank_weight: 1.0}
    arms: [lfl]
    why: a time-order ranking term in step 4 (weight 1), trex_time's Bradley-Terry loss on r_phi's
      summed rewards over snippet pairs of the observed policies, the later policy's preferred. lfl's
      reward ranks segments poorly here (correlation 0.10) where trex_time's, fitted on the same
      pairs, leads on the mean action; the term asks r_phi for both the inversion and the ranking.
      The clone is the baseline's
  rank_term_10:
    verdict: lost (lfl 1.18 / 0.74 / 0.74 on the mean action against weight 1's 1.19 / 0.93 / 0.87, 3 seeds)
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    set: {observer.neural_rank_weight: 10.0}
    arms: [lfl]
    why: rank_term with weight 10, where the ranking dominates step 4 (at weight 1 the consistency
      loss still fell from about 41 to 20 over the fit). The clone is the baseline's
