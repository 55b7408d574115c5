# Progress of the learner, for evaluation and plots only: the observer never learns from it.
std_msgs/Header header
string run_id
string env_id
uint32 policy_index        # the policy these numbers describe
uint64 env_steps           # environment steps so far, all parallel envs together
float64 return_mean        # mean true episodic return of this policy (grid world: soft score J)
float64 return_std
uint32 num_episodes        # episodes the mean is over (0: exact value, e.g. the grid world's J)
float64 steps_per_second
float64 mean_action_return_mean  # the same policy acting on its mean action (MuJoCo; NaN in the grid world)
