# Table 3 ablations on Hopper: scripts/bench_ablations lfl_nodes/config/ablations/hopper.yaml
# Each variant is mujoco_hopper.yaml with `set` applied (as bench_lfl_mujoco --set) and runs the
# PPO arms `arms`; the baseline row is Table 3's own seeds. `base`: the settings a variant was
# measured on where the file has changed since (applied before `set`; its runs are the reference).
# `verdict`: what the measured rows decided (kept, lost, open). Results: docs/results/table3_ablations.md
params_file: lfl_nodes/config/mujoco_hopper.yaml
seeds: 3
variants:
  observer_norm_reward:
    verdict: kept, the params-file default (paired +2.73 [+1.56, +3.75] on 3 seeds)
    base: {observer_policy.norm_reward: false, observer.neural_policy_std: fixed}  # measured before the observer's reward scaling and step 1's state-dependent std
    set: {observer_policy.norm_reward: true}
    arms: [lfl, clone_reward]
    why: the observer's PPO scales its reward by the running std of the discounted return
      (VecNormalize's reward scaling). Hopper is where lfl already beats clone_reward in Table 3, so
      this checks that scaling does not lose that
  baseline_rerun:
    base: {observer_policy.norm_reward: false, observer.neural_policy_std: fixed}  # measured before the observer's reward scaling and step 1's state-dependent std
    set: {}
    control: true
    arms: [lfl, clone_reward]
    why: the baseline's settings run again beside a variant measured on another machine (a seed's
      learner is the same run only on the same CPU model)
  state_std:
    verdict: kept, the params-file default (paired +0.90 [+0.12, +2.42] on 3 seeds)
    base: {observer.neural_policy_std: fixed}  # measured before it was the default
    set: {observer.neural_policy_std: state}
    arms: [lfl]
    why: step 1's policies with a state-dependent std (pi_phi unchanged), so that the improvement
      targets ln pi_{k+1}(a|s) and rho_k(s') can say in which states the learner grew surer. The one
      lever that lifted lfl on Reacher (2 of 3 seeds); on HalfCheetah it lost
