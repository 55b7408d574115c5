# A versioned reward-model checkpoint produced by the observer (Algorithm 1).
# Weights travel as safetensors bytes; nothing here is ever unpickled.
std_msgs/Header header
string run_id                # the learner run the model was fitted on
string env_id
uint32 version               # increases by one per fit of this observer
uint32[] policy_indices      # the learner policies (updates) whose trajectories were used

string architecture_json     # JSON: kind, dims, hidden sizes, alpha_m, gamma, ...
float64[] obs_mean           # normalisation the model expects (empty: none)
float64[] obs_var
float64 obs_count

uint8[] weights              # safetensors bytes of the reward model
string weights_sha256        # hex sha256 of weights

string[] loss_names          # final losses of the fit, by name
float64[] loss_values

# Optional: the cloned last observed policy, for the observer policy's initialisation.
string policy_architecture_json
uint8[] policy_weights       # safetensors bytes; empty when absent
string policy_sha256
