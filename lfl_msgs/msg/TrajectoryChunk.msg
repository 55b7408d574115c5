# A contiguous block of steps that ONE learner policy produced on ONE environment.
# It never carries rewards: the observer must infer them.
#
# Arrays are flat, row-major: observations[i * obs_dim + j] is feature j of step i.
# Discrete spaces (the grid world): num_states > 0 means each observation is a state index
# stored as float32 (obs_dim = 1); num_actions > 0 means each action is an action index stored
# as float32 (act_dim = 1). float32 holds every integer below 2^24 exactly.

std_msgs/Header header

string run_id              # one learner run; a new id on every learner start
uint32 policy_index        # the policy update that produced these steps; 0 = initial policy
uint32 env_index           # which of the learner's parallel environments
uint32 chunk_index         # sequence number within (run_id, policy_index, env_index), from 0
bool last_chunk            # true on the final chunk of this policy's trajectory on this env

uint32 obs_dim
uint32 act_dim
uint32 num_steps
uint32 num_states          # > 0: discrete observations (state indices); 0: continuous
uint32 num_actions         # > 0: discrete actions (action indices); 0: continuous

float32[] observations       # num_steps * obs_dim, raw (not normalised)
float32[] next_observations  # num_steps * obs_dim; the true s' even where the episode ended
float32[] actions            # num_steps * act_dim, as sampled by the policy (before clipping to the action space)
uint8[] terminated           # num_steps; 1 where s' is terminal (no bootstrap)
uint8[] truncated            # num_steps; 1 where the episode was cut by a time limit

# Observation normalisation in force for this policy (empty when the learner has none).
float64[] obs_mean           # obs_dim or 0
float64[] obs_var            # obs_dim or 0
float64 obs_count
