# Paper sec. 6.2, Table 3, Ant: PPO 32 envs x 2048 steps, observed updates 10..30 every 5 (this file:
# 15..35, below), observer PPO for 30 updates. scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
# Not the paper's: neural_clone_window 0 pools the observed policies' data (all 32 envs each) for the clone / reward
# initialisation (the paper fits the last one alone, 1; see docs/results/mujoco_HalfCheetah-v5.md);
# Ant terminates like Hopper, so termination leads to an absorbing state paid the minimum of the
# recovered reward on the observed pairs (neural_absorbing_quantile 0.0, the paper: 0). One bench run
# with the paper's learner and window (docs/results/mujoco_Ant-v5.md, at 6c21234): normalised -3.78
# sampled; over the authors' whole 76 updates that learner never clears the zero action (994.8) in
# either mode (docs/results/learner_curve_Ant-v5.md).
# Not the paper's: the learner starts with ln std -1 (init_log_std; the paper's 0). At std 1 a
# sampled step's control cost (about 2.1) exceeds Ant's survival reward (1); at std 0.37 the same
# PPO walks (docs/results/learner_curve_Ant-v5_init_log_std.md). The window 15..35 is the earliest
# of the paper's spacing whose last policy clears the zero action in both modes while rising on
# seed 0's learner curve (sampled 734 -> 1079, mean action 1029 -> 1682; 10..30 ends at 966
# sampled). Over Table 3's 5 seeds it clears it on the mean action on all 5 and sampled on 4
# (seed 2: 948; docs/results/analysis_Ant-v5.md).
# Not the paper's: the observer's PPO scales its reward by the running std of the discounted
# return (observer_policy norm_reward, VecNormalize's reward scaling); on HalfCheetah and Hopper,
# unscaled, the critic's loss is in the thousands and the shared gradient-norm clip starves the actor. Not measured on
# Ant; it lifted lfl on HalfCheetah and Hopper and changed nothing on Reacher (table3_ablations.md).
# Not the paper's: the learner publishes all 32 of its envs (publish_envs all; the paper observes
# one). On env 0's 2048 pairs of 105-dim observations the independent step-1 fits put each
# improvement's KL at 3-4 (the learner's: 0.03-0.06) and the clone's std far wider than the
# learner's; on 65,536 pairs at 0.07-0.09, and lfl scores 1.31 sampled against -0.21 (3 seeds).
learner:
  ros__parameters:
    env_id: Ant-v5
    num_envs: 32
    num_steps: 2048
    num_updates: 36      # policies 0..35
    anneal_updates: 76   # lr / clip decay over the authors' 5M-step run, stopped early
    publish_from: 15     # the observer sees policies 15, 20, .., 35
    publish_every: 5
    publish_envs: all    # all 32 envs per policy, 65,536 pairs (the paper: env 0; table3_ablations.md)
    init_log_std: -1.0   # the actor's ln std before the first update (the paper's: 0)
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: Ant-v5
    output_dir: out/observer_ant
    fit_every: 5         # one fit once all 5 observed policies are in
    window: 5
    algorithm: lfl       # or trex_time, the rival (docs/results/table3.md)
    neural_alpha_m: 0.7
    neural_gamma: 0.99
    neural_policy_steps: 1000
    neural_reward_init_steps: 3000
    neural_consistency_steps: 1000
    neural_clone_window: 0
    neural_state_head: 128
    neural_absorbing_quantile: 0.0
    trex_absorbing_quantile: 0.0     # the rival's absorbing state as Algorithm 1's
observer_policy:
  ros__parameters:
    env_id: Ant-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
    norm_reward: true    # rewards / running std of the discounted return (docs/results/table3_ablations.md)
