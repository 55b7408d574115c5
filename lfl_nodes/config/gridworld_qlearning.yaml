# Paper sec. 6.1, Table 2, qlearning learner: scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
learner:
  ros__parameters:
    env_id: gridworld
    learner: qlearning
    improvements: 0          # 0 = the paper's K for this learner
    trajectory_length: 1000  # pairs observed per policy
    q_lr: 0.5                # soft Q-learning step size
    q_passes: 3              # sweeps over each trajectory
    q_init: 0.0              # initial Q
    seed: 0
observer:
  ros__parameters:
    env_id: gridworld
    output_dir: out/observer_gridworld_qlearning
    fit_every: 1
    window: 0
    alpha_m: 0.7
    gamma: 0.96
    policy_prior: 0.1
    reward_form: state_action
    weighting: state
observer_policy:
  ros__parameters:
    env_id: gridworld
