# Paper sec. 6.2, Table 3, HalfCheetah: PPO 32 envs x 2048 steps, observed updates 30..40, observer PPO
# for 30 updates. scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
# Not the paper's: neural_policy_model drift fits the 11 observed policies as one time-conditioned
# network (the paper: one fit per trajectory, whose differences are fit noise here) and clones its
# last policy (see docs/results/analysis_HalfCheetah-v5.md).
# Not the paper's: the observer's PPO scales its reward by the running std of the discounted
# return (observer_policy norm_reward, VecNormalize's reward scaling); unscaled, its critic's
# loss is in the thousands and the shared gradient-norm clip starves the actor. Paired on the
# same learner runs, lfl's mean-action score +0.45 [+0.19, +0.92] over 3 seeds (table3_ablations.md).
# Not the paper's: step 4 also ranks the observed policies' snippets in time order (neural_rank_weight,
# trex_time's loss on r_phi); paired, lfl's mean-action score +0.07 [+0.00, +0.16] over 5 seeds and
# above clone_reward on each (table3_ablations.md, rank_term).
learner:
  ros__parameters:
    env_id: HalfCheetah-v5
    num_envs: 32
    num_steps: 2048
    num_updates: 41      # policies 0..40
    anneal_updates: 76   # lr / clip decay over the authors' 5M-step run, stopped early
    publish_from: 30     # the observer sees policies 30..40 (env 0 of 32: 2048 pairs each)
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: HalfCheetah-v5
    output_dir: out/observer_halfcheetah
    fit_every: 11        # one fit once all 11 observed policies are in
    window: 11
    algorithm: lfl       # or trex_time, the rival (docs/results/table3.md)
    neural_alpha_m: 0.7
    neural_gamma: 0.99
    neural_policy_steps: 1000
    neural_reward_init_steps: 3000   # unused with drift (its clone is its last policy)
    neural_consistency_steps: 1000
    neural_policy_model: drift
    neural_rank_weight: 1.0          # 0 = the paper's step 4
observer_policy:
  ros__parameters:
    env_id: HalfCheetah-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
    norm_reward: true    # rewards / running std of the discounted return (docs/results/table3_ablations.md)
