"""MuJoCo pipeline across three OS processes on a tiny config: chunks flow, a RewardModel arrives,
the observer policy trains PPO on it and publishes progress, and every process exits 0."""

import re
import signal
import threading

import numpy as np
import pytest
import torch
from conftest import ROOT

ENV = "InvertedPendulum-v5"


def ros2_run(processes, exe, *params):
    argv = [str(ROOT / "scripts/ros2"), "run", "lfl_nodes", exe, "--ros-args"]
    for p in params:
        argv += ["-p", p]
    return processes.start(argv, exe)


@pytest.mark.slow
def test_mujoco_pipeline_cross_process(processes, tmp_path):
    tiny_alg1 = ["neural_policy_steps:=30", "neural_reward_init_steps:=30", "neural_consistency_steps:=30"]
    observer = ros2_run(processes, "observer", f"env_id:={ENV}", f"output_dir:={tmp_path / 'obs'}", *tiny_alg1)
    policy = ros2_run(processes, "observer_policy", f"env_id:={ENV}", "num_envs:=2", "num_steps:=128",
                      "num_minibatches:=2", "num_updates:=2", "eval_every:=1", "eval_episodes:=2",
                      "exit_when_done:=true", f"metrics_dir:={tmp_path / 'metrics'}")  # fmt: skip
    learner = ros2_run(processes, "learner", f"env_id:={ENV}", "num_envs:=2", "num_steps:=256", "num_minibatches:=2",
                       "num_updates:=3", f"metrics_dir:={tmp_path / 'metrics'}")  # fmt: skip
    assert processes.wait(learner, timeout=240) == 0, processes.log(learner)
    assert processes.wait(policy, timeout=240) == 0, processes.log(policy) + processes.log(observer)
    observer.send_signal(signal.SIGINT)
    assert processes.wait(observer, timeout=60) == 0, processes.log(observer)
    lg, ob, po = processes.log(learner), processes.log(observer), processes.log(policy)
    assert "policy 2 (3/3)" in lg and "done: 3 policies published" in lg
    assert "policy 2 complete (256 steps)" in ob and "reward model v1" in ob and "dropped" not in ob
    assert "training PPO on reward model v" in po
    assert "observer update 1/2: true return" in po and "observer update 2/2: true return" in po
    assert list((tmp_path / "obs" / "checkpoints").glob("reward_v*_policy.safetensors"))
    # Metrics left behind, one row per update: PPO losses, timings, both scores.
    import csv

    (learner_csv,) = (tmp_path / "metrics").glob("learner_*.csv")
    rows = list(csv.DictReader(learner_csv.open()))
    assert [r["policy"] for r in rows] == ["0", "1", "2"] and all(float(r["loss_approx_kl"]) >= 0 for r in rows)
    assert float(rows[0]["seconds_env"]) > 0 and all(r["published"] == "1" and r["score"] for r in rows)
    rows = list(csv.DictReader((tmp_path / "metrics" / "observer_policy.csv").open()))
    assert [r["update"] for r in rows] == ["1", "2"] and all(float(r["mean_action_return"]) > 0 for r in rows)
    fits = list(csv.DictReader((tmp_path / "obs" / "metrics" / "algorithm1.csv").open()))
    assert fits and float(fits[0]["phase_seconds_consistency"]) > 0 and fits[-1]["policies"] == "0..2"
    progress = list(csv.DictReader((tmp_path / "obs" / "metrics" / "algorithm1_progress.csv").open()))
    ended = [(r["fit"], r["phase"]) for r in progress if r["done"] == "1"]
    assert ended[:4] == [("1", p) for p in ("policies", "divergences", "reward_init", "consistency")], ended


def test_learner_publishes_every_nth_policy_and_a_fit_is_cancelled_on_close(graph, tmp_path):
    from lfl_nodes.core.algorithm1 import FitCancelled
    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.learner import LearnerNode
    from lfl_nodes.nodes.observer import ObserverNode

    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=0, neural_policy_steps=10**7,
        neural_patience=0)))  # fmt: skip
    learner = graph.add(
        LearnerNode(
            context=graph.context,
            parameter_overrides=overrides(
                env_id=ENV, num_envs=2, num_steps=128, num_minibatches=2, num_updates=6, publish_from=1, publish_every=2
            ),
        )
    )
    graph.wait_for(lambda: learner.done, 240, "learner")
    assert learner.published == 3
    graph.wait_for(lambda: obs.buffer.complete_policies() == [1, 3, 5], 30, "policies 1, 3 and 5 only")
    # Shutting down cancels a running fit (here one of 10^7 steps) instead of waiting for it.
    assert obs.request_fit()
    future = obs.future
    graph.wait_for(future.running, 30, "the fit to start")
    closer = threading.Thread(target=obs.close, daemon=True)  # a broken cancel must fail, not hang
    closer.start()
    closer.join(timeout=60)
    assert not closer.is_alive() and future.done() and isinstance(future.exception(), FitCancelled)


def test_observer_policy_refuses_models_that_do_not_fit_its_env(graph, capfd):
    """Wrong (obs, act) dims and tensors that do not load are refused with a log line; the node stays
    up without training, and then accepts nothing older than what it already has."""
    import numpy as np

    from lfl_msgs.msg import RewardModel
    from lfl_nodes.core.checkpoint import RewardHeader, encode_tensors
    from lfl_nodes.nodes.common import LATCHED_QOS, REWARD_MODEL_TOPIC, overrides
    from lfl_nodes.nodes.conversions import reward_model_to_msg
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode

    policy = graph.add(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(env_id=ENV)))
    pub_node = graph.add(__import__("rclpy").create_node("model_pub", context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    weights = encode_tensors({"bogus": np.zeros(3, np.float32)})
    for version, (obs_dim, act_dim) in ((1, (17, 6)), (2, (4, 1))):  # HalfCheetah's dims, then the right ones
        arch = {"kind": "gaussian_log_density", "obs_dim": obs_dim, "act_dim": act_dim}
        header = RewardHeader("run", ENV, version, [0, 1], arch, obs_mean=[0.0] * obs_dim, obs_var=[1.0] * obs_dim,
                              obs_count=1.0)  # fmt: skip
        pub.publish(reward_model_to_msg(header, weights))
        graph.wait_for(lambda v=version: policy.refused == v, 10, f"refusal of v{version}")
    assert policy.version == 0 and policy.proc is None
    err = capfd.readouterr().err
    assert "v1 of run 'run' (wrong_env): architecture {'kind': 'gaussian_log_density', 'obs_dim': 17" in err
    assert f"does not fit {ENV} (obs, act) = (4, 1)" in err
    assert "refused reward model v2 of run 'run' (wrong_env): reward tensors do not load" in err


def test_observer_policy_swaps_in_a_newer_model_while_training(graph, capfd):
    """PPO runs in the node's child process; a model that arrives while it trains is swapped in
    there, and every evaluation after the swap carries the new version."""
    import numpy as np

    from lfl_msgs.msg import RewardModel
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.reward_fitting import fit_reward_model
    from lfl_nodes.core.trajectory import Trajectory
    from lfl_nodes.nodes.common import LATCHED_QOS, REWARD_MODEL_TOPIC, overrides
    from lfl_nodes.nodes.conversions import reward_model_to_msg
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode

    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    no = np.zeros(128, bool)
    trajs = [Trajectory(f32(128, 4), f32(128, 4), f32(128, 1), no, no, policy_index=k, obs_mean=np.zeros(4),
                        obs_var=np.ones(4), obs_count=1.0) for k in range(2)]  # fmt: skip
    tiny = Algorithm1Config(policy_steps=5, reward_init_steps=5, consistency_steps=5)
    header, weights, policy_bytes = fit_reward_model(trajs, "run", ENV, neural=tiny)
    policy = graph.add(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, num_envs=2, num_steps=64, num_minibatches=2, num_updates=4, eval_every=2, eval_episodes=1,
        exit_when_done=True)))  # fmt: skip
    pub_node = graph.add(__import__("rclpy").create_node("model_pub2", context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    header.version = 1
    pub.publish(reward_model_to_msg(header, weights, policy_bytes))
    graph.wait_for(lambda: policy.proc is not None, 10, "training started")
    header.version = 2  # the child is still starting up: the swap comes before its first step
    pub.publish(reward_model_to_msg(header, weights, policy_bytes))
    graph.wait_for(lambda: policy.done, 120, "training done")
    assert [p.update_index for p in policy.history] == [2, 4]
    assert all(p.reward_model_version == 2 for p in policy.history) and policy.version == 2
    err = capfd.readouterr().err
    assert "switched to reward model v2" in err and "observer update 1/4" in err
    # Each update's line gives its rate and the seconds left at the pace so far; none after the last.
    lines = {k: next(x for x in err.splitlines() if f"observer update {k}/4" in x) for k in (1, 4)}
    assert re.search(r"observer update 1/4: \d+ steps/s, ETA \d+ s$", lines[1]), lines[1]
    assert lines[4].endswith("steps/s, ETA 0 s") and "true return" in lines[4], lines[4]


def test_observer_train_gives_the_observer_policy_nodes_scores_for_the_same_checkpoint(graph, tmp_path):
    """The offline path (observer_train on a checkpoint file, no DDS) and the node path (the
    RewardModel over DDS, PPO in the node's child) train the same policy: same clone scores, same
    scores at every evaluation, both modes, for the same settings and seed."""
    from lfl_msgs.msg import RewardModel
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.checkpoint import save_checkpoint
    from lfl_nodes.core.policy_file import read_policy
    from lfl_nodes.core.ppo import PPOConfig, train
    from lfl_nodes.core.reward_fitting import fit_reward_model
    from lfl_nodes.nodes.common import LATCHED_QOS, REWARD_MODEL_TOPIC, overrides
    from lfl_nodes.nodes.conversions import reward_model_to_msg
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode
    from lfl_nodes.nodes.observer_train import configs, train_policy

    small = {"num_envs": 2, "num_steps": 64, "num_minibatches": 2}
    trajs = [u.trajectory for u in train(PPOConfig(env_id=ENV, num_updates=2, seed=0, **small))]
    tiny = Algorithm1Config(policy_steps=10, reward_init_steps=10, consistency_steps=10)
    header, weights, policy_bytes = fit_reward_model(trajs, "run", ENV, neural=tiny)
    header.version = 1
    ckpt = save_checkpoint(tmp_path / "ckpt", header, weights, policy_bytes)
    settings = {"env_id": ENV, **small, "num_updates": 4, "eval_every": 2, "eval_episodes": 2, "seed": 5}

    offline = train_policy(ckpt, tmp_path / "offline", *configs("", settings), progress=lambda m: None)
    node = graph.add(ObserverPolicyNode(context=graph.context,
                                        parameter_overrides=overrides(**settings, exit_when_done=True,
                                                                      policy_dir=str(tmp_path / "live"))))  # fmt: skip
    pub_node = graph.add(__import__("rclpy").create_node("model_pub3", context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    pub.publish(reward_model_to_msg(header, weights, policy_bytes))
    graph.wait_for(lambda: node.done, 120, "training done")
    live = [(p.update_index, p.return_mean, p.mean_action_return_mean) for p in node.history]
    assert live == [(c["update"], c["return"], c["mean_action_return"]) for c in offline[1:]]
    bc = {(p.bc_return_mean, p.bc_mean_action_return_mean) for p in node.history}
    assert bc == {(offline[0]["return"], offline[0]["mean_action_return"])}  # the clone, scored once
    # Both paths leave the same last policy on disk, read back checked.
    live_actor, live_norm, live_meta = read_policy(tmp_path / "live")
    off_actor, off_norm, _ = read_policy(tmp_path / "offline")
    assert live_actor.keys() == off_actor.keys() and all(torch.equal(live_actor[k], off_actor[k]) for k in off_actor)
    assert np.array_equal(live_norm.mean, off_norm.mean) and live_meta["update"] == 4
    assert live_meta["mean_action_return"] == offline[-1]["mean_action_return"] and live_meta["reward_model"] == 1
    assert live_meta["run_id"] == "run" and live_meta["reward_sha256"] == header.sha256


def test_learner_refuses_a_schedule_shorter_than_its_run(graph):
    import pytest

    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.learner import LearnerNode

    for bad in (2, -1):
        with pytest.raises(ValueError, match="anneal_updates must be 0 or at least num_updates"):
            LearnerNode(context=graph.context, parameter_overrides=overrides(env_id=ENV, num_updates=3,
                                                                             anneal_updates=bad))  # fmt: skip


def test_learner_publishes_the_envs_of_publish_envs_and_the_observer_pools_them(graph, tmp_path):
    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.learner import LearnerNode
    from lfl_nodes.nodes.observer import ObserverNode

    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=0)))  # fmt: skip
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, num_envs=4, num_steps=64, num_minibatches=2, num_updates=2, publish_envs="1,3")))  # fmt: skip
    graph.wait_for(lambda: learner.done, 240, "learner")
    graph.wait_for(lambda: len(obs.buffer.complete) == 4, 30, "2 policies x 2 envs")
    assert sorted(obs.buffer.complete) == [(0, 1), (0, 3), (1, 1), (1, 3)]
    assert [t.num_steps for t in obs.buffer.trajectories()] == [128, 128]  # both envs' 64 steps per policy


def test_the_observer_can_run_trex_time_and_the_observer_policy_trains_on_it(graph, tmp_path, capfd):
    import json

    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.learner import LearnerNode
    from lfl_nodes.nodes.observer import ObserverNode
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode

    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=3, algorithm="trex_time", trex_pairs=50,
        trex_steps=5, trex_ensemble=2, neural_policy_steps=10, neural_reward_init_steps=10)))  # fmt: skip
    policy = graph.add(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, num_envs=2, num_steps=64, num_minibatches=2, num_updates=2, eval_every=1, eval_episodes=1,
        exit_when_done=True)))  # fmt: skip
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, num_envs=2, num_steps=128, num_minibatches=2, num_updates=3)))  # fmt: skip
    graph.wait_for(lambda: learner.done, 240, "learner")
    graph.wait_for(lambda: obs.latest_msg is not None, 120, "a T-REX model")
    arch = json.loads(obs.latest_msg.architecture_json)
    assert arch["kind"] == "trex_state" and arch["ensemble"] == 2 and arch["trex"]["pairs"] == 50
    assert arch["algorithm1"]["policy_steps"] == 10  # the clone's settings
    graph.wait_for(lambda: policy.done, 120, "observer policy trained on it")
    assert [p.update_index for p in policy.history] == [1, 2] and policy.version == 1
    assert "T-REX on 3 policies: preferences done in" in capfd.readouterr().err
    with __import__("pytest").raises(ValueError, match="algorithm must be one of lfl, trex_time"):
        ObserverNode(context=graph.context, parameter_overrides=overrides(env_id=ENV, algorithm="gail",
                                                                          output_dir=str(tmp_path / "o2")))  # fmt: skip


def test_the_learner_node_runs_stable_baselines3_as_its_backend(graph, tmp_path):
    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.learner import LearnerNode
    from lfl_nodes.nodes.observer import ObserverNode

    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=0)))  # fmt: skip
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, backend="sb3", num_updates=3, publish_from=1, eval_episodes=2)))  # fmt: skip
    assert learner.run_id.startswith(f"{ENV}-sb3-")
    graph.wait_for(lambda: learner.done, 240, "SB3 learner")
    assert learner.published == 2 and learner.exit_code == 0
    graph.wait_for(lambda: obs.buffer.complete_policies() == [1, 2], 30, "SB3's rollouts 1 and 2")
    trajs = obs.buffer.trajectories()
    assert [t.num_steps for t in trajs] == [2048, 2048]  # SB3's default n_steps, one env
    assert all(t.obs_mean.size == 0 for t in trajs)  # no VecNormalize: raw observations, no statistics
    ends = np.flatnonzero(trajs[0].terminated | trajs[0].truncated)
    assert len(ends) > 0 and trajs[0].terminated[ends].all()  # InvertedPendulum ends by falling
    with __import__("pytest").raises(ValueError, match="backend must be lfl or sb3"):
        LearnerNode(context=graph.context, parameter_overrides=overrides(env_id=ENV, backend="cleanrl"))
