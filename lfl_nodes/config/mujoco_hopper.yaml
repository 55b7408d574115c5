# Paper sec. 6.2, Table 3, Hopper: PPO 32 envs x 2048 steps, observed updates 10..30 every 5, observer PPO
# for 30 updates. scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
# Not the paper's: neural_clone_window 0 pools the 5 observed trajectories for the clone / reward
# initialisation (the paper fits the last one alone, 1; see docs/results/mujoco_Hopper-v5.md); a reward
# state term (neural_state_head 128); termination leads to an absorbing state paid the minimum of the
# recovered reward on the observed pairs (neural_absorbing_quantile 0.0; the paper: 0), without which
# the observer learned to fall (normalised -2.17, with it 2.01 on seed 0; docs/results/analysis_Hopper-v5.md).
# Not the paper's: the observer's PPO scales its reward by the running std of the discounted
# return (observer_policy norm_reward, VecNormalize's reward scaling); unscaled, its critic's
# loss is in the thousands and the shared gradient-norm clip starves the actor. Paired on the
# same learner runs, lfl's mean-action score +2.22 [+1.56, +2.88] over 2 seeds (table3_ablations.md).
# Not the paper's: step 1's policies have a state-dependent std (neural_policy_std state; pi_phi
# keeps the learner's fixed-std class), so that the improvement targets can say where the learner
# grew surer. Paired on the same learner runs, lfl's mean-action score +0.90 [+0.12, +2.42] over
# 3 seeds (table3_ablations.md), as on Reacher; on HalfCheetah it changed nothing.
learner:
  ros__parameters:
    env_id: Hopper-v5
    num_envs: 32
    num_steps: 2048
    num_updates: 31      # policies 0..30
    anneal_updates: 76   # lr / clip decay over the authors' 5M-step run, stopped early
    publish_from: 10     # the observer sees policies 10, 15, .., 30 (env 0 of 32: 2048 pairs each)
    publish_every: 5
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: Hopper-v5
    output_dir: out/observer_hopper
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
    neural_policy_std: state   # step 1's std a function of the state (table3_ablations.md)
observer_policy:
  ros__parameters:
    env_id: Hopper-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
    norm_reward: true    # rewards / running std of the discounted return (docs/results/table3_ablations.md)
