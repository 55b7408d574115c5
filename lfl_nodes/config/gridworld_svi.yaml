# Paper sec. 6.1, Table 2, svi learner: scripts/ros2 run lfl_nodes <node> --ros-args --params-file <this file>
learner:
  ros__parameters:
    env_id: gridworld
    learner: svi
    improvements: 0          # 0 = the paper's K for this learner
    trajectory_length: 1000  # pairs observed per policy
    svi_step: 0.25           # Q <- Q + step (T Q - Q); 1.0 = plain soft value iteration
    svi_model: experience    # experience (the learner's own transitions) | true
    seed: 0
observer:
  ros__parameters:
    env_id: gridworld
    output_dir: out/observer_gridworld_svi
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
