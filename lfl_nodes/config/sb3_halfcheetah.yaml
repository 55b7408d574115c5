# The observer on a learner this project did not write: Stable-Baselines3's PPO with SB3's defaults
# (one env, 2048 steps per rollout, 10 epochs of minibatches of 64), observed on its rollouts 140..150
# (11 consecutive policies, 2048 pairs each, as Table 3's env 0). 300k env steps: SB3's defaults learn
# HalfCheetah slowly, and there its returns still rise. The observer and observer policy as Table 3's
# (lfl_nodes/config/mujoco_halfcheetah.yaml). scripts/bench_sb3_learner runs it
# (docs/results/sb3_learner.md); scripts/demo --params-file <this file> runs one seed.
learner:
  ros__parameters:
    env_id: HalfCheetah-v5
    backend: sb3
    num_updates: 151     # SB3 rollouts 0..150
    publish_from: 140
    eval_episodes: 10
    seed: 0
observer:
  ros__parameters:
    env_id: HalfCheetah-v5
    output_dir: out/observer_sb3_halfcheetah
    fit_every: 11        # one fit once all 11 observed policies are in
    window: 11
    neural_alpha_m: 0.7
    neural_gamma: 0.99
    neural_policy_steps: 1000
    neural_consistency_steps: 1000
    neural_policy_model: drift
observer_policy:
  ros__parameters:
    env_id: HalfCheetah-v5
    num_envs: 32
    num_updates: 30
    eval_every: 5
    eval_episodes: 10
    seed: 1
