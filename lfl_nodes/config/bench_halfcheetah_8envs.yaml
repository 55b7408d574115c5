# Half a two-core machine's learner: HalfCheetah PPO on 8 envs x 2048 steps (8 minibatches: the paper's
# 2048-row minibatches), one torch thread. scripts/bench_ros_overhead and scripts/bench_bags run two of
# it side by side for 8 updates; the observer sections only make the file a whole run of the nodes.
learner:
  ros__parameters:
    env_id: HalfCheetah-v5
    num_envs: 8
    num_steps: 2048
    num_minibatches: 8
    num_updates: 8
    torch_threads: 1
    seed: 0
observer:
  ros__parameters:
    env_id: HalfCheetah-v5
    output_dir: out/observer_bench_halfcheetah_8envs
observer_policy:
  ros__parameters:
    env_id: HalfCheetah-v5
