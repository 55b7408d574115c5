"""One entry point from trajectories to a serialised reward model, shared by the live observer
node and the offline (bag) observer, so both produce the same bytes from the same messages."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict

from lfl_nodes.core.algorithm1 import Algorithm1Config, StopCheck
from lfl_nodes.core.algorithm1 import fit_reward as fit_neural
from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, model_tensors
from lfl_nodes.core.algorithm1_tabular import fit_reward as fit_tabular
from lfl_nodes.core.checkpoint import RewardHeader, encode_tensors
from lfl_nodes.core.trajectory import Trajectory


def fit_reward_model(
    trajectories: list[Trajectory],
    run_id: str,
    env_id: str,
    tabular: TabularAlgorithm1Config | None = None,
    neural: Algorithm1Config | None = None,
    should_stop: StopCheck = None,
    progress: Callable[[str, float, bool], None] | None = None,
) -> tuple[RewardHeader, bytes, bytes]:
    """(header without version, reward safetensors bytes, cloned-policy safetensors bytes).
    Discrete trajectories use the tabular Algorithm 1, continuous ones the neural one; the header's
    architecture records the settings that produced the model (``algorithm1``). ``progress``:
    see algorithm1.fit_reward (neural only)."""
    if trajectories and trajectories[0].num_states > 0:
        cfg = tabular or TabularAlgorithm1Config()
        model = fit_tabular(trajectories, cfg)
        reward, arch, policy, policy_arch, losses = model_tensors(model, cfg)
        arch = {**arch, "algorithm1": asdict(cfg)}
        header = RewardHeader(run_id=run_id, env_id=env_id, version=0, policy_indices=model.policy_indices,
                              architecture=arch, losses=losses, policy_architecture=policy_arch)  # fmt: skip
        return header, encode_tensors(reward), encode_tensors(policy)
    cfg = neural or Algorithm1Config()
    m = fit_neural(trajectories, cfg, should_stop, progress=progress)
    header = RewardHeader(
        run_id=run_id, env_id=env_id, version=0, policy_indices=m.policy_indices,
        architecture={**m.architecture, "algorithm1": asdict(cfg)},
        losses=m.losses, obs_mean=m.obs_mean.tolist(), obs_var=m.obs_var.tolist(), obs_count=m.obs_count,
        policy_architecture={"kind": "gaussian_actor", "obs_dim": m.architecture["obs_dim"],
                             "act_dim": m.architecture["act_dim"], "hidden": m.architecture["hidden"]},
    )  # fmt: skip
    to_np = lambda d: {k: v.numpy() for k, v in d.items()}  # noqa: E731
    return header, encode_tensors(to_np(m.reward_state)), encode_tensors(to_np(m.cloned_policy))
