# Table 3 ablations on Ant: scripts/bench_ablations lfl_nodes/config/ablations/ant.yaml
# Each variant is mujoco_ant.yaml with `set` applied (as bench_lfl_mujoco --set) and runs the
# PPO arms `arms`; the baseline row is Table 3's own seeds. `base`: the settings a variant was
# measured on where the file has changed since (applied before `set`; its runs are the reference).
# `verdict`: what the measured rows decided (kept, lost, open). Results: docs/results/table3_ablations.md
params_file: lfl_nodes/config/mujoco_ant.yaml
seeds: 3
variants:
  drift:
    base: {learner.publish_envs: ""}  # measured on env 0 alone, before all_envs
    verdict: not adopted (lfl paired +0.03 [-0.01, +0.06] on 3 seeds, below its own clone)
    set: {observer.neural_policy_model: drift}
    arms: [lfl, clone_reward]
    why: step 1 as one time-conditioned policy model (HalfCheetah's and Reacher's setting) in place
      of Hopper's independent fits. On Table 3's seed 0 the independent fits, 2048 pairs of Ant's
      105-dim observations each, put the KL of each observed improvement at 3.5-3.9 where the
      learner's is 0.03-0.05, and the pooled clone acts with a wider std than the learner's last
      policy (its sampled return 213 against 1096); the drift model's clone is its last policy
  state_std:
    base: {learner.publish_envs: ""}  # measured on env 0 alone, before all_envs
    verdict: lost (lfl paired -0.04 [-0.06, -0.01] on 3 seeds, lower on every seed)
    set: {observer.neural_policy_std: state}
    arms: [lfl]
    why: step 1's policies with a state-dependent std (pi_phi unchanged), so that the improvement
      targets ln pi_{k+1}(a|s) and rho_k(s') can say in which states the learner grew surer. Kept on
      Hopper (paired +0.90 on 3 seeds, the same independent fits as Ant's) and on Reacher (+0.12 on 5)
  critic_warmup:
    base: {learner.publish_envs: ""}  # measured on env 0 alone, before all_envs
    verdict: not adopted (lfl paired -0.01 [-0.05, +0.03] on 3 seeds)
    set: {observer_policy.critic_warmup: 3}
    arms: [lfl, clone_reward, true_reward]
    why: the observer's PPO fits its new critic alone for the first 3 of its 30 updates, the clone
      held. On Table 3's seeds 0-1 even the true reward from the clone gains only 0.43-0.45 of the
      learner's improvement in 30 updates (the learner, with a trained critic, gains all of it in
      20); an untrained critic's first advantages are noise that the clone follows
  all_envs:
    base: {learner.publish_envs: ""}  # env 0 alone, the default it was measured against
    verdict: kept, the params-file default (lfl sampled -0.21 to 1.31, mean action paired +0.06 [-0.02, +0.22] on 3 seeds)
    set: {learner.publish_envs: all}
    arms: [lfl, clone_reward]
    why: all 32 of the learner's envs per policy (65,536 pairs, 32x the data of env 0). Ant's
      independent step-1 fits on 2048 pairs of 105-dim observations put each observed improvement's
      KL at 3.5-3.9 on seed 0 where the learner's is 0.03-0.05, and the clone both arms start from scores 0.32
      on the mean action; more pairs per policy is the lever that lifted Reacher's clone (0.57 to 0.90).
      Measured, the fitted KL per improvement falls to 0.07-0.09, the clone acts at the learner's std
      (ln std -1.41, the env-0 clone -1.2) and scores 0.64 on the mean action, lfl's reward
      correlates at 0.96 over every source (0.93 before). Both PPO arms still end below their clone
      on the mean action on every seed, lfl below clone_reward on 2 of 3; the sampled gain is the
      clone's std, lfl narrows from it as much as the baseline does (0.13 in ln std)
  budget_60:
    verdict: "open, 2 of 3 seeds run (lfl paired +0.06 and -0.03 on the mean action, never above clone_reward)"
    set: {observer_policy.num_updates: 60}
    arms: [lfl, clone_reward]
    why: the observer's PPO for 60 updates in place of 30 (both arms, the same budget for each). In
      30 updates from the clone even the true reward gains 0.43-0.66 of the learner's improvement on
      the mean action, so a reward better than the clone's may show only with a longer budget. The
      true reward's arm is left out (about 14 minutes a seed on a 2-core VM at 60 updates)
  state_only:
    verdict: not adopted (lfl paired +0.01 [-0.08, +0.18] on 3 seeds, below clone_reward and its clone on the mean action)
    set: {observer.neural_reward_input: state, observer.neural_state_head: 0}
    arms: [lfl]
    why: sec. 4.3's state-only recovery, R(s) in place of r_phi(s, a) in the consistency step (R(s)
      is itself a state term, so no state head), a reward that alpha_m ln pi cannot dominate (it
      cannot pay for acting like the clone, only for the states reached). On Ant T-REX's state-only reward is the best learned one (Table 3), and
      Ant's reward (forward speed, survival, contact cost) is nearly all in the state; lost on
      HalfCheetah and Reacher (3 seeds each). The clone is the baseline's
  window_5_35:
    verdict: lost (lfl below clone_reward on the mean action on 3 of 3 seeds; on the baseline's scale lfl 0.06, 0.40, 0.05 against 0.20, 0.51, 0.41, the pooled clone 0.50-0.53 against 0.58-0.67)
    set: {learner.publish_from: 5, observer.window: 7, observer.fit_every: 7}  # the node fits all 7
    arms: [lfl, clone_reward]
    why: a longer window on the same learner run, policies 5..35 every 5 (7 in place of 5, 1.4x the
      pairs and 6 improvements in place of 4), reaching back to where the learner still gains most
      per update. Ant's default already spaces its policies 5 updates apart (the paper's spacing), so
      this is the window lever left to try
  residual_alpha:
    set: {observer.neural_residual: true, observer.neural_residual_scale: 0.7}
    arms: [lfl]
    why: r_phi - alpha_m ln pi_phi (alpha_m = 0.7), the lfl reward less clone_reward's, Theorem 2's
      r_bar without the clone's log-density; lost on HalfCheetah and Reacher (3 seeds each). The
      clone is the baseline's
  rank_term:
    verdict: "open, inside the noise, not yet the default: lfl paired +0.06 [-0.01, +0.21] on the mean action over 5 seeds (up on 4), IQM 0.48 against clone_reward's 0.46 (P 0.56); sampled +0.04 [+0.00, +0.11], 1.28 against 1.22 (P 0.56). Still below the clone on every seed and below trex_time. The default once Table 3's Ant row is rerun on it (about 45 min a seed)"
    set: {observer.neural_rank_weight: 1.0}
    arms: [lfl]
    why: the time-order ranking term in step 4 (weight 1), kept on HalfCheetah (+0.07 on the mean
      action over 5 seeds). On Ant trex_time, fitted on the same time-order pairs, leads both modes
      (0.86 against lfl's 0.42 on the mean action). The clone is the baseline's
