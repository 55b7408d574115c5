"""One entry point from trajectories to a serialised reward model, shared by the live observer
node and the offline (bag) observer, so both produce the same bytes from the same messages."""

from __future__ import annotations

from dataclasses import asdict

from lfl_nodes.core.algorithm1 import Algorithm1Config, Progress, StopCheck
from lfl_nodes.core.algorithm1 import fit_reward as fit_neural
from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config, model_tensors
from lfl_nodes.core.algorithm1_tabular import fit_reward as fit_tabular
from lfl_nodes.core.checkpoint import RewardHeader, encode_tensors
from lfl_nodes.core.provenance import git_commit
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.trex import TrexConfig, fit_trex

ALGORITHMS = ("lfl", "trex_time")  # the continuous reward learners: Algorithm 1, T-REX with time-order preferences


def fit_reward_model(
    trajectories: list[Trajectory],
    run_id: str,
    env_id: str,
    tabular: TabularAlgorithm1Config | None = None,
    neural: Algorithm1Config | None = None,
    should_stop: StopCheck = None,
    progress: Progress = None,
    algorithm: str = "lfl",
    trex: TrexConfig | None = None,
) -> tuple[RewardHeader, bytes, bytes]:
    """(header without version, reward safetensors bytes, cloned-policy safetensors bytes).
    Discrete trajectories use the tabular Algorithm 1; continuous ones the neural one
    (``algorithm="lfl"``) or T-REX with time-order preferences (``"trex_time"``, its clone fitted
    as Algorithm 1 fits it, with ``neural``). The header's architecture records the settings that
    produced the model (``algorithm1``, ``trex``), its ``commit`` the code's (core.provenance).
    ``progress``: see algorithm1.fit_reward (neural only)."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    if trajectories and trajectories[0].num_states > 0:
        cfg = tabular or TabularAlgorithm1Config()
        model = fit_tabular(trajectories, cfg)
        reward, arch, policy, policy_arch, losses = model_tensors(model, cfg)
        arch = {**arch, "algorithm1": asdict(cfg)}
        header = RewardHeader(run_id=run_id, env_id=env_id, version=0, policy_indices=model.policy_indices,
                              architecture=arch, losses=losses, policy_architecture=policy_arch,
                              commit=git_commit())  # fmt: skip
        return header, encode_tensors(reward), encode_tensors(policy)
    cfg = neural or Algorithm1Config()
    if algorithm == "trex_time":
        trex = trex or TrexConfig()
        m = fit_trex(trajectories, trex, cfg, should_stop, progress=progress)
        settings = {"trex": asdict(trex), "algorithm1": asdict(cfg)}  # the clone is Algorithm 1's
    else:
        m = fit_neural(trajectories, cfg, should_stop, progress=progress)
        settings = {"algorithm1": asdict(cfg)}
    header = RewardHeader(
        run_id=run_id, env_id=env_id, version=0, policy_indices=m.policy_indices,
        architecture={**m.architecture, **settings},
        losses=m.losses, obs_mean=m.obs_mean.tolist(), obs_var=m.obs_var.tolist(), obs_count=m.obs_count,
        policy_architecture={"kind": "gaussian_actor", "obs_dim": m.architecture["obs_dim"],
                             "act_dim": m.architecture["act_dim"],
                             "hidden": int(m.cloned_policy["mean.0.weight"].shape[0])},  # the clone's, not the reward's
        commit=git_commit(),
    )  # fmt: skip
    to_np = lambda d: {k: v.numpy() for k, v in d.items()}  # noqa: E731
    return header, encode_tensors(to_np(m.reward_state)), encode_tensors(to_np(m.cloned_policy))
