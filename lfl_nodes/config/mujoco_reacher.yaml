# Paper sec. 6.2, Table 3, Reacher: PPO 32 envs x 2048 steps, observed updates 10..20, observer PPO
# for 30 updates. scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
# Not the paper's: neural_policy_model drift fits the 11 observed policies as one time-conditioned
# network and clones its last policy (the paper: one fit per trajectory; here those fits see a KL of
# 3.57 per improvement against the true 0.011). See docs/results/mujoco_Reacher-v5.md.
# Not the paper's: the observer's PPO scales its reward by the running std of the discounted
# return (observer_policy norm_reward, VecNormalize's reward scaling); on HalfCheetah and Hopper,
# unscaled, the critic's loss is in the thousands and the shared gradient-norm clip starves the actor. Here the loss is
# small and it changed nothing (paired -0.05 [-0.15, +0.04], 3 seeds; table3_ablations.md); on for
# consistency with the other envs, where it lifts lfl.
# Not the paper's: step 1's policies have a state-dependent std (neural_policy_std state; pi_phi
# keeps the learner's fixed-std class), so that the improvement targets can say where the learner
# grew surer. Paired on the same learner runs, lfl's mean-action score +0.12 [+0.01, +0.22] over
# 5 seeds (table3_ablations.md); on HalfCheetah it changed nothing.
# Not the paper's: step 4 also ranks the observed policies' snippets in time order (neural_rank_weight,
# trex_time's loss on r_phi); paired, lfl's mean-action score +0.14 [-0.07, +0.26] over 5 seeds,
# inside the noise but the direction it took on HalfCheetah and Ant (table3_ablations.md, rank_term).
learner:
  ros__parameters:
    env_id: Reacher-v5
    num_envs: 32
    num_steps: 2048
    num_updates: 21      # policies 0..20
    anneal_updates: 76   # lr / clip decay over the authors' 5M-step run, stopped early
    publish_from: 10     # the observer sees policies 10..20 (env 0 of 32: 2048 pairs each)
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: Reacher-v5
    output_dir: out/observer_reacher
    fit_every: 11        # one fit once all 11 observed policies are in
    window: 11
    algorithm: lfl       # or trex_time, the rival (docs/results/table3.md)
    neural_alpha_m: 0.7
    neural_gamma: 0.99
    neural_policy_steps: 1000
    neural_reward_init_steps: 3000
    neural_consistency_steps: 1000
    neural_clone_window: 0
    neural_policy_model: drift
    neural_policy_std: state   # step 1's std a function of the state (table3_ablations.md)
    neural_rank_weight: 1.0    # 0 = the paper's step 4
observer_policy:
  ros__parameters:
    env_id: Reacher-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
    norm_reward: true    # rewards / running std of the discounted return (docs/results/table3_ablations.md)
