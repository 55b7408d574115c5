# The observer on a learner this project did not write: Stable-Baselines3's PPO with SB3's defaults
# (one env, 2048 steps per rollout), observed on its rollouts 80, 85, .., 100 (5 policies, 2048 pairs
# each), 200k env steps, where its returns still rise. The observer and observer policy as Table 3's
# (lfl_nodes/config/mujoco_hopper.yaml: pooled clone, reward state term, absorbing state).
# scripts/bench_sb3_learner runs it (docs/results/sb3_learner.md).
learner:
  ros__parameters:
    env_id: Hopper-v5
    backend: sb3
    num_updates: 101     # SB3 rollouts 0..100
    publish_from: 80
    publish_every: 5
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: Hopper-v5
    output_dir: out/observer_sb3_hopper
    fit_every: 5         # one fit once all 5 observed policies are in
    window: 5
    neural_alpha_m: 0.7
    neural_gamma: 0.99
    neural_policy_steps: 1000
    neural_reward_init_steps: 3000
    neural_consistency_steps: 1000
    neural_clone_window: 0
    neural_state_head: 128
    neural_absorbing_quantile: 0.0
observer_policy:
  ros__parameters:
    env_id: Hopper-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
