# scripts/demo's default run: mujoco_halfcheetah.yaml (the paper's learner, observed updates 30..40,
# Algorithm 1 with the drift policy model and the ranking term) with the observer's PPO cut from 30
# to 20 updates; its reward scaled as in every mujoco file (norm_reward). tests/test_experiment_params.py
# checks that the two files differ only there.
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
    neural_policy_model: drift
    neural_rank_weight: 1.0          # 0 = the paper's step 4
observer_policy:
  ros__parameters:
    env_id: HalfCheetah-v5
    num_envs: 32
    num_updates: 20
    norm_reward: true    # rewards / running std of the discounted return (docs/results/table3_ablations.md)
    eval_every: 5
    eval_episodes: 10
    seed: 1
