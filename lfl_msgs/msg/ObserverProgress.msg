# Progress of the observer's own policy, scored on the TRUE reward (evaluation only).
std_msgs/Header header
string run_id
uint32 reward_model_version  # the reward model the policy is being trained on
uint32 reward_model_num_policies  # how many learner policies that model was fitted on
uint32 update_index          # the observer's own policy updates so far
uint64 env_steps
float64 return_mean          # mean true episodic return (grid world: soft score J)
float64 return_std
uint32 num_episodes
float64 bc_return_mean       # baseline: true return of the cloned last observed policy (NaN: none)
float64 mean_action_return_mean  # the same policy acting on its mean action (MuJoCo; NaN in the grid world)
float64 bc_mean_action_return_mean  # the clone acting on its mean action (MuJoCo; NaN: none, grid world)
