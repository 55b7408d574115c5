"""The three nodes in one process on one executor: the grid-world LfL pipeline end to end."""

import re
import signal
from collections import Counter

import numpy as np
import pytest

from lfl_msgs.msg import LearnerProgress, RewardModel, TrajectoryChunk
from lfl_msgs.srv import ObserverStatus, TriggerInference
from lfl_nodes.core.checkpoint import latest_checkpoint, load_checkpoint
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    LEARNER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
    STATUS_SERVICE,
    TRAJECTORY_QOS,
    TRAJECTORY_TOPIC,
    TRIGGER_SERVICE,
    overrides,
)
from lfl_nodes.nodes.conversions import trajectory_to_chunks
from lfl_nodes.nodes.learner import LearnerNode
from lfl_nodes.nodes.observer import ObserverNode
from lfl_nodes.nodes.observer_policy import ObserverPolicyNode


def recorder(graph, msg_type, topic, qos):
    import rclpy

    node = graph.add(rclpy.create_node(f"rec_{abs(hash(topic)) % 10**6}", context=graph.context))
    got = []
    node.create_subscription(msg_type, topic, got.append, qos)
    return node, got


def call(graph, node, srv_type, name, request, timeout=10.0):
    client = node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=timeout)
    future = client.call_async(request)
    graph.wait_for(future.done, timeout, f"{name} answer")
    return future.result()


def test_pipeline_observer_beats_learner(graph, tmp_path):
    out = str(tmp_path / "obs")
    _, learner_progress = recorder(graph, LearnerProgress, LEARNER_PROGRESS_TOPIC, PROGRESS_QOS)
    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=out)))
    policy = graph.add(ObserverPolicyNode(context=graph.context))
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(learner="spi", seed=0)))
    graph.wait_for(lambda: learner.done, 60, "learner to finish")
    graph.wait_for(lambda: len(learner_progress) == 4, 10, "learner progress")
    # Fits coalesce while one runs, so the version count varies; the last one covers everything.
    graph.wait_for(lambda: observer.fitted_on == (0, 1, 2, 3), 30, "the fit on all policies")
    graph.wait_for(lambda: policy.history and policy.history[-1].reward_model_version == observer.version, 10,
                   "observer_policy to switch")  # fmt: skip
    assert observer.buffer.complete_policies() == [0, 1, 2, 3]
    last = policy.history[-1]
    learner_last = learner_progress[-1].return_mean
    assert learner_progress[-1].policy_index == 3 and learner_last == pytest.approx(4.179, abs=1e-3)
    assert last.return_mean > learner_last
    assert np.isfinite(last.bc_return_mean)
    # Checkpoints on disk: one per version, verified on load.
    header, weights, policy_bytes = load_checkpoint(latest_checkpoint(tmp_path / "obs" / "checkpoints"))
    assert header.version == observer.version and header.policy_indices == [0, 1, 2, 3] and policy_bytes
    status = call(graph, observer, ObserverStatus, STATUS_SERVICE, ObserverStatus.Request())
    assert list(status.complete_policies) == [0, 1, 2, 3] and status.latest_version == observer.version
    assert sum(status.rejected_counts) == 0 and status.buffered_steps == 4000


def _gridworld_chunks(seed=0, policies=3, run="run-a"):
    from lfl_nodes.core.gridworld import make_gridworld
    from lfl_nodes.core.gridworld_learners import GridLearnerConfig, run_learner

    steps = list(run_learner(make_gridworld(), GridLearnerConfig(learner="spi", seed=seed)))[:policies]
    return [trajectory_to_chunks(s.trajectory, run, max_steps=400) for s in steps]


def test_faulty_chunks_are_counted_dropped_and_node_keeps_serving(graph, tmp_path, capfd):
    import rclpy

    params = overrides(output_dir=str(tmp_path), fit_every=0)
    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=params))
    pub_node = graph.add(rclpy.create_node("faulty_pub", context=graph.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    p0, p1, p2 = _gridworld_chunks()
    for m in p0:
        pub.publish(m)
    malformed = _gridworld_chunks()[1][0]
    malformed.num_steps += 1
    nan = _gridworld_chunks()[1][1]
    nan.observations[0] = float("nan")
    foreign = _gridworld_chunks(run="run-b")[1][0]
    for bad in (malformed, nan, p0[1], p1[1], foreign):  # malformed, NaN, duplicate, out of order, foreign
        pub.publish(bad)
    for m in p1:
        pub.publish(m)
    graph.wait_for(lambda: observer.buffer.complete_policies() == [0, 1], 10, "two complete policies")
    rejected = dict(observer.buffer.rejected)
    assert rejected == {"malformed": 2, "duplicate": 1, "out_of_order": 1, "foreign_run": 1}
    dropped = [ln for ln in capfd.readouterr().err.splitlines() if "[observer]: dropped chunk (policy" in ln]
    # One log line per dropped chunk, naming its reason (the counts above are the interface).
    reasons = [re.search(r"\b(malformed|duplicate|out_of_order|foreign_run)\b", ln) for ln in dropped]
    assert len(dropped) == 5 and sorted(m.group(1) for m in reasons) == sorted(Counter(rejected).elements())
    reply = call(graph, pub_node, TriggerInference, TRIGGER_SERVICE, TriggerInference.Request())
    assert reply.accepted and reply.next_version == 1
    graph.wait_for(lambda: observer.version == 1, 20, "triggered fit")
    status = call(graph, pub_node, ObserverStatus, STATUS_SERVICE, ObserverStatus.Request())
    counts = dict(zip(status.rejected_reasons, status.rejected_counts, strict=True))
    assert counts["malformed"] == 2 and counts["foreign_run"] == 1 and status.latest_version == 1


def test_a_full_disk_drops_the_chunk_and_the_model_and_the_observer_keeps_serving(graph, tmp_path, monkeypatch):
    """A chunk that cannot be stored is counted (store_failed) and not taken; a fitted model that
    cannot be saved is not published (a restart could not restore it) and its version not used."""
    import rclpy

    import lfl_nodes.nodes.observer as observer_module

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path),
                                                                                          fit_every=0)))  # fmt: skip
    pub_node = graph.add(rclpy.create_node("full_disk_pub", context=graph.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    p0, p1 = _gridworld_chunks(policies=2)
    with monkeypatch.context() as m:
        m.setattr(observer_module, "save_chunk", disk_full)
        pub.publish(p0[0])
        graph.wait_for(lambda: observer.buffer.rejected["store_failed"] == 1, 10, "the unstored chunk counted")
    assert observer.buffer.accepted_chunks == 0 and not list(tmp_path.rglob("*.safetensors"))
    for msg in p0 + p1:  # the same chunk again, once the disk has room
        pub.publish(msg)
    graph.wait_for(lambda: observer.buffer.complete_policies() == [0, 1], 10, "two complete policies")
    _, models = recorder(graph, RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    with monkeypatch.context() as m:
        m.setattr(observer_module, "save_checkpoint", disk_full)
        assert call(graph, pub_node, TriggerInference, TRIGGER_SERVICE, TriggerInference.Request()).accepted
        graph.wait_for(lambda: observer.fits_started == 1 and observer.future is None, 20, "a fit that cannot be saved")
    assert observer.version == 0 and not models and latest_checkpoint(tmp_path / "checkpoints") is None
    assert call(graph, pub_node, TriggerInference, TRIGGER_SERVICE, TriggerInference.Request()).accepted
    graph.wait_for(lambda: observer.version == 1 and models, 20, "the next fit saved and published as v1")
    assert models[-1].version == 1 and load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))[0].version == 1


def test_observer_restart_reloads_chunks_and_checkpoints(make_graph, tmp_path):
    import rclpy

    params = overrides(output_dir=str(tmp_path))
    p0, p1, p2 = _gridworld_chunks()
    g1 = make_graph()
    first = g1.add(ObserverNode(context=g1.context, parameter_overrides=params))
    pub_node = g1.add(rclpy.create_node("restart_pub", context=g1.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    g1.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    for m in p0 + p1 + p2[:2]:  # policy 2 is cut after two of its three chunks
        pub.publish(m)
    g1.wait_for(lambda: first.buffer.accepted_chunks == 8 and first.version >= 1 and first.future is None, 20,
                "chunks and a fit")  # fmt: skip
    version = first.version
    g1.close()  # the observer goes down mid-run

    g2 = make_graph()
    second = g2.add(ObserverNode(context=g2.context, parameter_overrides=params))
    assert second.version == version and second.buffer.accepted_chunks == 8
    assert second.buffer.complete_policies() == [0, 1] and second.buffer.partial_policies() == [2]
    pub_node = g2.add(rclpy.create_node("restart_pub2", context=g2.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    g2.wait_for(lambda: pub.get_subscription_count() > 0, 10, "rediscovery")
    pub.publish(p2[2])  # the rest of policy 2 completes the trajectory: nothing was lost
    g2.wait_for(lambda: second.buffer.complete_policies() == [0, 1, 2], 10, "policy 2 complete")
    g2.wait_for(lambda: second.fitted_on == (0, 1, 2), 20, "a fit on all three")
    assert second.version > version
    _, models = recorder(g2, RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    g2.wait_for(lambda: models and models[-1].version == second.version, 10, "latched latest model")


def _corrupt_stored_chunk(path, what: str) -> None:
    """Change a stored chunk file the way a disk, a hand or a bug would: ``*_stale`` keeps the stored
    checksum, ``*_resigned`` writes a checksum that matches the changed content."""
    import json

    from safetensors import safe_open
    from safetensors.numpy import save_file

    from lfl_nodes.core.trajectory_store import _digest

    with safe_open(str(path), framework="numpy") as f:
        metadata = dict(f.metadata())
        arrays = {k: f.get_tensor(k).copy() for k in f.keys()}  # noqa: SIM118 (safe_open is no dict)
    meta = json.loads(metadata["lfl"])
    change, signed = what.rsplit("_", 1)
    if change == "nan":
        arrays["observations"][3, 0] = np.nan
    elif change == "state":
        arrays["observations"][3, 0] = (arrays["observations"][3, 0] + 1) % 25  # still a valid state
    elif change == "obs_dim":
        meta["obs_dim"] = 2
    elif change == "missing_key":
        del meta["num_states"]
    metadata["lfl"] = json.dumps(meta)
    if change == "no_checksum":
        del metadata["sha256"]
    elif signed == "resigned":
        metadata["sha256"] = _digest(arrays, metadata["lfl"])
    save_file(arrays, str(path), metadata=metadata)


@pytest.mark.parametrize("what", ["nan_stale", "nan_resigned", "state_stale", "obs_dim_stale", "obs_dim_resigned",
                                  "missing_key_stale", "missing_key_resigned", "no_checksum_stale"])  # fmt: skip
def test_a_stored_chunk_corrupt_at_restart_is_quarantined_and_the_rest_restored(graph, tmp_path, capfd, what):
    """A restarted observer finds one of its stored chunks changed (NaN, a state, the header's obs_dim,
    a header key gone, the checksum gone): that file goes to quarantine/ with an error line naming it,
    never into the buffer; every other chunk is restored, and the node keeps serving (the chunk sent
    again is taken)."""
    from lfl_nodes.core.trajectory_store import save_chunk
    from lfl_nodes.nodes.conversions import chunk_to_trajectory

    chunks = _gridworld_chunks()  # 3 policies x 3 chunks
    for m in (m for policy in chunks for m in policy):
        save_chunk(tmp_path / "chunks", m.run_id, m.chunk_index, m.last_chunk, chunk_to_trajectory(m))
    bad = tmp_path / "chunks" / "run-a" / "p000002_e000_c00002.safetensors"  # policy 2's last chunk
    _corrupt_stored_chunk(bad, what)

    params = overrides(output_dir=str(tmp_path), fit_every=0)
    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=params))
    b = observer.buffer
    assert b.accepted_chunks == 8 and b.complete_policies() == [0, 1] and b.partial_policies() == [2]
    assert not bad.exists() and [p.name for p in (tmp_path / "quarantine").iterdir()] == [f"run-a_{bad.name}"]
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "quarantined" in ln]
    assert len(lines) == 1 and f"['{bad.name}']" in lines[0] and str(bad) in lines[0], err
    assert "Traceback" not in err and sum(b.rejected.values()) == 0  # restoring counts no live rejects
    observer.on_chunk(chunks[2][2])  # the chunk again, as the learner would resend it
    assert b.complete_policies() == [0, 1, 2] and bad.exists()  # taken, and stored anew


@pytest.mark.slow
def test_a_corrupt_latest_checkpoint_is_quarantined_and_its_version_never_reused(make_graph, tmp_path):
    import rclpy

    params = overrides(output_dir=str(tmp_path))
    g1 = make_graph()
    first = g1.add(ObserverNode(context=g1.context, parameter_overrides=params))
    pub_node = g1.add(rclpy.create_node("q_pub", context=g1.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    g1.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    for m in [m for chunks in _gridworld_chunks() for m in chunks]:
        pub.publish(m)
    g1.wait_for(lambda: first.version >= 2 and first.future is None and first.fitted_on == (0, 1, 2), 30, "fits")
    last = first.version
    g1.close()
    ckpt = tmp_path / "checkpoints"
    good = {p.name: p.read_bytes() for p in ckpt.glob(f"reward_v{last - 1:04d}*")}
    bad = ckpt / f"reward_v{last:04d}.safetensors"
    bad.write_bytes(bytes([bad.read_bytes()[0] ^ 1]) + bad.read_bytes()[1:])  # one flipped byte
    (tmp_path / "chunks" / ".half_written.tmp").write_bytes(b"x")  # a kill mid-write

    g2 = make_graph()
    second = g2.add(ObserverNode(context=g2.context, parameter_overrides=params))
    assert second.version == last and second.latest_msg.version == last - 1  # the newest that verifies
    assert sorted(p.name for p in (tmp_path / "quarantine").iterdir()) == sorted(
        f"checkpoints_reward_v{last:04d}{s}" for s in (".json", ".safetensors", "_policy.safetensors")
    )
    assert not (tmp_path / "chunks" / ".half_written.tmp").exists()
    assert sum(second.buffer.rejected.values()) == 0  # restoring counts no live rejects
    assert second.request_fit()
    newest = lambda: max(int(p.stem[8:12]) for p in ckpt.glob("reward_v*.json"))  # noqa: E731
    # Read from this thread while the executor fits and writes (a restore can queue a second fit
    # behind the requested one): wait until the newest file on disk is the observer's version.
    g2.wait_for(lambda: second.version > last and second.future is None and second.pending_window is None
                and newest() == second.version, 60, "new fits")  # fmt: skip
    assert not (ckpt / f"reward_v{last:04d}.json").exists()  # the quarantined version is never written again
    assert {p.name: p.read_bytes() for p in ckpt.glob(f"reward_v{last - 1:04d}*")} == good  # untouched


def test_observer_policy_refuses_bad_checksum(graph, tmp_path):
    import rclpy

    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path))))
    pub_node = graph.add(rclpy.create_node("traj_pub", context=graph.context))
    pub = pub_node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    for chunks in _gridworld_chunks():
        for m in chunks:
            pub.publish(m)
    graph.wait_for(lambda: observer.fitted_on == (0, 1, 2) and observer.future is None, 20, "the final model")
    good = observer.latest_msg
    policy = graph.add(ObserverPolicyNode(context=graph.context))
    model_pub = pub_node.create_publisher(RewardModel, "lfl/reward_model", LATCHED_QOS)
    bad = RewardModel()
    for f in good.get_fields_and_field_types():
        setattr(bad, f, getattr(good, f))
    bad.version = 99
    bad.weights = bytes([bad.weights[0] ^ 1]) + bytes(bad.weights[1:])
    graph.wait_for(lambda: policy.version == good.version, 10, "the good model")
    model_pub.publish(bad)
    graph.wait_for(lambda: policy.refused == 1, 10, "refusal")
    assert policy.version == good.version < 99
    # Malformed headers are refused (and counted) too, never a crash; the node keeps its model.
    for i, (field, value) in enumerate([("architecture_json", "null"), ("architecture_json", "[1]"),
                                        ("policy_indices", []), ("obs_var", [float("nan")])]):  # fmt: skip
        worse = RewardModel()
        for f in good.get_fields_and_field_types():
            setattr(worse, f, getattr(good, f))
        worse.version = 100 + i
        if field == "obs_var":
            worse.obs_mean = [0.0]
        setattr(worse, field, value)
        model_pub.publish(worse)
        graph.wait_for(lambda n=i: policy.refused == 2 + n, 10, f"refusal of {field}={value!r}")
    assert policy.version == good.version


def _mutated(msg: RewardModel, **fields) -> RewardModel:
    out = RewardModel()
    for f in msg.get_fields_and_field_types():
        setattr(out, f, getattr(msg, f))
    for f, v in fields.items():
        setattr(out, f, v)
    return out


def test_observer_policy_counts_its_refusals_by_reason_on_its_status_service(graph, domain_id):
    """Bad RewardModels over DDS to a live observer_policy: each refused and counted by reason, the
    counts readable on its status service (lfl/observer_policy/status) and with observer_status --policy."""
    import json
    import os
    import subprocess
    import sys

    import rclpy
    from conftest import grid_reward_model

    from lfl_msgs.srv import ObserverPolicyStatus
    from lfl_nodes.core.checkpoint import encode_tensors, sha256
    from lfl_nodes.nodes.common import POLICY_STATUS_SERVICE

    policy = graph.add(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(run_id="run")))
    pub_node = graph.add(rclpy.create_node("model_pub", context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() > 0, 10, "discovery")
    good = grid_reward_model(version=1)
    arch = json.loads(good.architecture_json)
    nan = np.full((arch["num_states"], arch["num_actions"]), np.nan)
    sent = [
        ("foreign_run", _mutated(good, run_id="other", version=5)),
        ("not_newer", _mutated(good, version=0)),
        ("checksum", _mutated(good, version=2, weights_sha256="0" * 64)),
        ("malformed", _mutated(good, version=2, architecture_json="[1]")),
        ("wrong_env", _mutated(good, version=2, architecture_json=json.dumps({**arch, "num_states": 3}))),
        (
            "not_finite",
            _mutated(
                good,
                version=2,
                weights=encode_tensors({"reward": nan}),
                weights_sha256=sha256(encode_tensors({"reward": nan})),
            ),
        ),  # fmt: skip
        (None, good),  # taken
        ("not_newer", good),  # the same model again: taken once
    ]
    for i, (_, m) in enumerate(sent):
        pub.publish(m)
        graph.wait_for(lambda n=i: policy.refused + policy.accepted_models == n + 1, 10, f"model {i} handled")
    status = call(graph, pub_node, ObserverPolicyStatus, POLICY_STATUS_SERVICE, ObserverPolicyStatus.Request())
    expected = Counter(reason for reason, _ in sent if reason)
    assert dict(zip(status.refused_reasons, status.refused_counts, strict=True)) == {
        r: expected[r] for r in status.refused_reasons
    }
    assert set(expected) <= set(status.refused_reasons)
    assert status.accepted_models == 1 and status.version == 1 and status.progress_messages == 1
    # The command line reads the same counts.
    code = "from lfl_nodes.nodes.observer_status import main; main()"
    r = subprocess.run([sys.executable, "-c", code, "--policy"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "ROS_DOMAIN_ID": str(domain_id)})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "refused: foreign_run=1, not_newer=2, checksum=1, malformed=1, wrong_env=1, not_finite=1" in r.stdout
    assert "reward model version: 1" in r.stdout and "accepted reward models: 1" in r.stdout


def test_a_latched_bad_model_is_refused_again_after_a_restart(graph, processes):
    """A bad RewardModel stays latched (transient local) on the topic: an observer_policy process
    refuses it, counts it and keeps running; restarted, it gets the same model again and again
    refuses and counts it, without a crash (finding 5: a latched bad model crashed it on every restart)."""
    import signal

    import rclpy
    from conftest import grid_reward_model

    from lfl_msgs.srv import ObserverPolicyStatus
    from lfl_nodes.nodes.common import POLICY_STATUS_SERVICE

    pub_node = graph.add(rclpy.create_node("latching_pub", context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    pub.publish(_mutated(grid_reward_model(version=7), architecture_json="null"))  # latched before any reader
    for start in range(2):
        p = processes.python_module("lfl_nodes.nodes.observer_policy", name=f"observer_policy{start}")
        counts: dict = {}
        while counts.get("malformed", 0) == 0:
            assert p.poll() is None, processes.log(p)
            status = call(graph, pub_node, ObserverPolicyStatus, POLICY_STATUS_SERVICE, ObserverPolicyStatus.Request(),
                          timeout=60)  # fmt: skip
            counts = dict(zip(status.refused_reasons, status.refused_counts, strict=True))
        assert sum(counts.values()) == 1 and status.version == 0 and status.accepted_models == 0
        assert p.poll() is None
        p.send_signal(signal.SIGINT)
        assert processes.wait(p, timeout=60) == 0, processes.log(p)
        assert "refused reward model v7 of run 'run' (malformed)" in processes.log(p)
        assert "Traceback" not in processes.log(p)
        graph.wait_for(lambda: pub.get_subscription_count() == 0, 30, "the stopped reader to leave")


def test_wrong_parameters_are_refused_with_a_clear_error(graph):
    with pytest.raises(ValueError, match="learner must be one of"):
        LearnerNode(context=graph.context, parameter_overrides=overrides(learner="bogus"))
    with pytest.raises(ValueError, match="parameter 'bag' is required"):
        from lfl_nodes.nodes.bag_tools import BagReplay

        BagReplay(context=graph.context)


def test_a_ctrl_c_during_shutdown_does_not_cut_the_cleanup_short(processes):
    p = processes.python("slow_close_node.py")
    processes.wait_for_line(p, "closing")
    p.send_signal(signal.SIGINT)
    assert processes.wait(p, timeout=60) == 0, processes.log(p)
    log = processes.log(p)
    assert "closed cleanly" in log and "shutdown complete" in log and "Traceback" not in log, log


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_node_from_its_main_thread_with_its_context_up(processes, sig):
    # rclpy's own handler shut the context down from its C++ thread under the spinning main thread,
    # which once hung a node in DDS until SIGTERM; the node's main thread stops it, in order.
    p = processes.python("ctrl_c_node.py")
    processes.wait_for_line(p, "spinning")
    p.send_signal(sig)
    assert processes.wait(p, timeout=60) == 0, processes.log(p)
    log = processes.log(p)
    assert "context up at close: True" in log and "shutdown complete" in log and "Traceback" not in log, log


def test_a_shutdown_that_hangs_ends_the_process_with_its_stacks(processes):
    processes.env["LFL_SHUTDOWN_GRACE_S"] = "3"
    p = processes.python("hanging_node.py")
    assert processes.wait(p, timeout=60) == 1, processes.log(p)
    log = processes.log(p)
    assert "hanging_node: shutting down" in log and "closed; destroying" not in log
    assert "Timeout (0:00:03)!" in log and "in close" in log and "hanging_node.py" in log, log


@pytest.fixture
def policy_node(graph):
    """An observer_policy node that is never spun: each test calls its callbacks itself."""
    made = []

    def make(**params):
        made.append(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(**params)))
        return made[-1]

    yield make
    for n in made:
        n.close()
        n.destroy_node()


def _grid_model(version: int, reward: np.ndarray):
    from conftest import grid_reward_model

    from lfl_nodes.core.checkpoint import encode_tensors, sha256

    weights = encode_tensors({"reward": reward})
    return _mutated(grid_reward_model(version=version), weights=weights, weights_sha256=sha256(weights))


def test_a_model_that_fails_while_being_taken_is_counted_and_the_previous_one_kept(policy_node, monkeypatch, capfd):
    """Any error while taking one model (the solver, the decoder, ...) is refused and counted; the
    node keeps its model and takes the next good one. Ctrl-C is not swallowed."""
    from conftest import grid_reward_model

    import lfl_nodes.nodes.observer_policy as observer_policy

    node = policy_node()
    node.on_model(grid_reward_model(version=1))
    before = node.policy

    def fail(*a):
        raise RuntimeError("soft value iteration did not reach tol=1e-12 in 100000 iterations")

    monkeypatch.setattr(observer_policy, "grid_observer_policy", fail)
    node.on_model(grid_reward_model(version=2))
    monkeypatch.setattr(observer_policy, "msg_to_reward_model", lambda m: {}["BF16"])  # a decoder error unwrapped
    node.on_model(grid_reward_model(version=3))
    assert dict(node.refusals) == {"unusable": 1, "malformed": 1}
    assert node.version == 1 and node.policy is before and len(node.history) == 1 and node.accepted_models == 1
    err = capfd.readouterr().err
    assert "refused reward model v2 of run 'run' (unusable): RuntimeError: soft value iteration" in err
    assert "refused reward model v3 of run 'run' (malformed): KeyError: 'BF16'" in err
    monkeypatch.undo()

    def interrupt(*a):
        raise KeyboardInterrupt

    monkeypatch.setattr(observer_policy, "grid_observer_policy", interrupt)
    with pytest.raises(KeyboardInterrupt):
        node.on_model(grid_reward_model(version=4))
    monkeypatch.undo()
    node.on_model(grid_reward_model(version=5))
    assert node.version == 5 and node.accepted_models == 2 and node.refused == 2


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # the 0 ln 0 soft_mdp masks, of a hard policy
def test_a_huge_finite_grid_reward_is_refused_out_of_range(policy_node, capfd):
    """1e308 is finite but overflows soft value iteration (it ran 100,000 iterations, then raised):
    refused at the door; a reward at the bound is taken."""
    from lfl_nodes.core.gridworld import make_gridworld
    from lfl_nodes.nodes.observer_policy import MAX_GRID_REWARD

    w = make_gridworld()
    node = policy_node()
    huge = np.zeros((w.num_states, w.num_actions))
    huge[3, 1] = 1e308
    node.on_model(_grid_model(1, huge))
    assert dict(node.refusals) == {"out_of_range": 1} and node.version == 0 and node.policy is None
    assert "refused reward model v1 of run 'run' (out_of_range)" in capfd.readouterr().err
    node.on_model(_grid_model(2, w.r / np.abs(w.r).max() * -MAX_GRID_REWARD))
    assert node.version == 2 and node.accepted_models == 1 and np.isfinite(node.policy).all()
    assert np.isfinite(node.history[-1].return_mean)


def test_a_waiting_node_holds_only_the_newest_model(policy_node):
    """While it waits for progress subscribers the node holds one model: an older held one is
    superseded (counted), a foreign or older arrival is refused and does not displace it."""
    from conftest import grid_reward_model

    from lfl_msgs.srv import ObserverPolicyStatus

    node = policy_node(run_id="run", wait_for_progress_subscribers=1)
    for v in (1, 2, 3):
        node.on_message(grid_reward_model(version=v))
    node.on_message(grid_reward_model(version=9, run_id="other"))
    node.on_message(grid_reward_model(version=2))
    node._drain()  # still no subscriber: nothing taken
    assert node.pending.version == 3 and node.version == 0 and node.accepted_models == 0
    assert dict(node.refusals) == {"superseded": 2, "foreign_run": 1, "not_newer": 1}
    node.cfg.wait_for_progress_subscribers = 0  # as if the watcher matched
    node._drain()
    assert node.pending is None and node.version == 3 and node.accepted_models == 1
    status = node.on_status(ObserverPolicyStatus.Request(), ObserverPolicyStatus.Response())
    counts = dict(zip(status.refused_reasons, status.refused_counts, strict=True))
    assert {k: v for k, v in counts.items() if v} == {"superseded": 2, "foreign_run": 1, "not_newer": 1}
    assert {"out_of_range", "unusable"} <= set(counts)
