# A seconds-long run of the whole MuJoCo pipeline (the tests' size): 2 envs x 256 steps, policies 1
# and 2 observed, 30-step Algorithm 1 fits, 2 observer PPO updates. Not a result: a smoke run.
learner:
  ros__parameters:
    env_id: InvertedPendulum-v5
    num_envs: 2
    num_steps: 256
    num_minibatches: 2
    num_updates: 3
    publish_from: 1
    eval_episodes: 2
    seed: 0
observer:
  ros__parameters:
    env_id: InvertedPendulum-v5
    output_dir: out/observer_tiny
    fit_every: 2
    window: 2
    neural_policy_steps: 30
    neural_reward_init_steps: 30
    neural_consistency_steps: 30
    neural_policy_model: drift
observer_policy:
  ros__parameters:
    env_id: InvertedPendulum-v5
    num_envs: 2
    num_steps: 256
    num_minibatches: 2
    num_updates: 2
    eval_every: 5
    eval_episodes: 2
    seed: 1
