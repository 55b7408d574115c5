# Table 3 ablations on Reacher: scripts/bench_ablations lfl_nodes/config/ablations/reacher.yaml
# Each variant is mujoco_reacher.yaml with `set` applied (as bench_lfl_mujoco --set) and runs the
# PPO arms `arms`; the baseline row is Table 3's own seeds. `base`: the settings a variant was
# measured on where the file has changed since (applied before `set`; its runs are the reference).
# `verdict`: what the measured rows decided (kept, lost, open). Results: docs/results/table3_ablations.md
params_file: lfl_nodes/config/mujoco_reacher.yaml
seeds: 3
variants:
  observer_norm_reward:
    verdict: kept, the params-file default (no change here)
    base: {observer_policy.norm_reward: false, observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before the observer's reward scaling and step 1's state-dependent std
    set: {observer_policy.norm_reward: true}
    arms: [lfl, clone_reward]
    why: the observer's PPO scales its reward by the running std of the discounted return
      (VecNormalize's reward scaling). On HalfCheetah (3 seeds) it lifted both lfl and clone_reward
      on the mean action, lfl to about clone_reward's level
  baseline_rerun:
    base: {observer_policy.norm_reward: false, observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before the observer's reward scaling and step 1's state-dependent std
    set: {}
    control: true
    arms: [lfl, clone_reward]
    why: the baseline's settings run again beside a variant measured on another machine (a seed's
      learner is the same run only on the same CPU model)
  state_only:
    base: {observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before step 1's state-dependent std
    verdict: lost
    set: {observer.neural_reward_input: state}
    arms: [lfl]
    why: sec. 4.3's state-only recovery, R(s) in place of r_phi(s, a) in the consistency step (equal
      to the true reward up to a constant under deterministic dynamics). It cannot pay for acting like
      the clone, only for the states reached (Reacher's reward is the fingertip's distance to the
      target, in the state, less a control cost); the clone is the baseline's
  all_envs:
    base: {observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before step 1's state-dependent std
    verdict: not adopted, 3 seeds (the clone rises to 0.90, both PPO arms fall from it)
    set: {learner.publish_envs: all}
    arms: [lfl, clone_reward]
    why: all 32 of the learner's envs per policy (65,536 pairs, 32x the data of env 0). Each
      50-step episode draws a new target, so env 0 shows each policy 41 targets; lfl's reward and
      the clone that both arms start from are fitted on them, and lfl moves the mean away from a
      good clone (analysis_Reacher-v5.md). On HalfCheetah it lost (3 seeds, before reward scaling)
  all_envs_default:
    verdict: "open at 5 seeds: lfl 0.84 / 0.76 / 0.81 / 0.51 / 0.62 on the mean action against Table 3's 0.59 / 0.72 / 0.71 / 0.58 / 0.62 (up on 3, down 0.07 on seed 3), still below its clone (0.87-0.93) on every seed; not the default"
    set: {learner.publish_envs: all}
    arms: [lfl, clone_reward]
    why: all_envs again on today's params file (step 1's state-dependent std), so that its verdict
      is one on the default; the row above is its reference on the older base
  residual_alpha:
    base: {observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before step 1's state-dependent std
    verdict: lost
    set: {observer.neural_residual: true, observer.neural_residual_scale: 0.7}
    arms: [lfl]
    why: r_phi - alpha_m ln pi_phi (alpha_m = 0.7), the lfl reward less clone_reward's. Here lfl's
      reward ranks segments well (correlation 0.96) but is dominated by the action term, which ranks
      policies by how close they act to the clone; this keeps only what inverting the improvements
      added to step 3. On HalfCheetah it lost (3 seeds, before reward scaling)
  residual_alpha_default:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: lost (lfl -7.30 / -5.21 / -4.74 on the mean action, reward correlation -0.48..-0.87, 3 seeds)
    set: {observer.neural_residual: true, observer.neural_residual_scale: 0.7}
    arms: [lfl]
    why: residual_alpha again on today's params file (step 1's state-dependent std), so that its
      verdict is one on the default; the row above is its reference on the older base
  state_std:
    verdict: kept, the params-file default (paired +0.12 [+0.01, +0.22] on 5 seeds, still below clone_reward)
    base: {observer.neural_policy_std: fixed, observer.neural_rank_weight: 0.0}  # measured before it was the default
    set: {observer.neural_policy_std: state}
    arms: [lfl]
    why: step 1's policies with a state-dependent std (pi_phi unchanged), so that the improvement
      targets ln pi_{k+1}(a|s) and rho_k(s') can say in which states the learner grew surer (a
      Reacher policy near its target narrows there first). On HalfCheetah it lost (3 seeds)
  trust_region_5:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: lost (paired -0.13 [-0.78, +0.25] on 3 seeds)
    set: {observer.neural_beta_m: 3.5}
    arms: [lfl]
    why: the learner modelled as a trust-region step (KL penalty beta_m = 3.5 to its last policy, as
      PPO keeps near it) instead of a soft-greedy one; the inverted reward then peaks beta_m / alpha_m
      = 5 updates ahead of the learner. Reacher's learner moves by a KL of about 0.011 an update, so
      the soft-greedy model reads each small step as the whole of what the reward asks. On
      HalfCheetah it changed nothing (paired -0.01, 3 seeds, before reward scaling)
  spaced_window:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: lost (lfl below clone_reward on 2 of 3 seeds, both below their clone)
    set: {learner.num_updates: 31, learner.publish_every: 2}
    arms: [lfl, clone_reward]
    why: every 2nd policy of 10..30 (11 policies, as the baseline), so that each observed improvement
      is two of the learner's updates and its KL about twice the baseline's. On HalfCheetah it lost
      (3 seeds)
  state_head:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: not adopted (lfl paired -0.12 [-0.61, +0.16] on 3 seeds, -0.61 / +0.16 / +0.10; P(lfl > clone_reward) 0.22 on the mean action)
    set: {observer.neural_state_head: 128}
    arms: [lfl]
    why: a state term c(s) in r, the part of Theorem 2's r_bar that can rank states (ln pi_phi, whose
      std is state-independent, has the same maximum in every state), on the current default
      (step 1's state-dependent std). Reacher's reward is nearly all the fingertip's distance to the
      target, a state quantity. Lost on HalfCheetah (3 seeds, before reward scaling). The clone is
      the baseline's
  consistency_3000:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: lost (lfl paired -0.11 [-0.17, -0.02] on 3 seeds, lower on every seed)
    set: {observer.neural_consistency_steps: 3000}
    arms: [lfl]
    why: 3000 steps of the consistency fit (step 4) in place of 1000. Step 4, inverting the
      improvements, is all that lfl's reward adds to clone_reward's ln pi_phi, from which it starts;
      if 1000 full-batch steps leave r_phi near that start, the action term keeps ranking actions by
      closeness to the clone. The clone is the baseline's
  rank_term:
    base: {observer.neural_rank_weight: 0.0}  # measured before the ranking term
    verdict: "kept, the params-file default: lfl paired +0.14 [-0.07, +0.26] on the mean action over 5 seeds (up on 3), IQM 0.64 against clone_reward's 0.60 (P 0.40) with a std of 0.06 against 0.23; sampled +0.00 (1.28 against 1.26, P 0.76). Inside the noise here; kept for the same direction as on HalfCheetah (+0.07 on 5 seeds) and Ant (+0.06 on 5)"
    set: {observer.neural_rank_weight: 1.0}
    arms: [lfl]
    why: the time-order ranking term in step 4 (weight 1; trex_time's Bradley-Terry loss on r_phi's
      summed rewards over snippet pairs of the observed policies), kept on HalfCheetah (+0.07 on the
      mean action over 5 seeds). Here lfl's reward already ranks segments well (correlation 0.96)
      and trex_time's does not (0.66), so the question is whether it moves lfl above clone_reward.
      The clone is the baseline's
