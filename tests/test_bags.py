"""rosbag2 bags: record a live grid-world run, replay it, run the observer offline on it; an
independent MCAP reader decodes it; bad bags are refused by name with nothing left behind."""

import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import rclpy
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from lfl_nodes.core.checkpoint import latest_checkpoint, load_checkpoint
from lfl_nodes.nodes.bag_io import BagError, lfl_typestore, read_bag
from lfl_nodes.nodes.bag_observer import offline_observer
from lfl_nodes.nodes.bag_tools import BagRecorder, BagReplay, bag_summary
from lfl_nodes.nodes.common import TRAJECTORY_TOPIC, overrides
from lfl_nodes.nodes.learner import LearnerNode
from lfl_nodes.nodes.observer import ObserverNode


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, request):
    """A live grid-world run (SPI learner) recorded to MCAP, with the live observer's outputs."""
    from conftest import InProcessGraph, _next_domain_id

    tmp = tmp_path_factory.mktemp("recorded")
    g = InProcessGraph(_next_domain_id())
    try:
        rec = g.add(BagRecorder(context=g.context, parameter_overrides=overrides(output=str(tmp / "bag"))))
        obs = g.add(ObserverNode(context=g.context, parameter_overrides=overrides(output_dir=str(tmp / "live"))))
        learner = g.add(LearnerNode(context=g.context, parameter_overrides=overrides(
            learner="spi", seed=0, chunk_steps=300, wait_for_subscribers=2)))  # fmt: skip
        g.wait_for(lambda: learner.done, 60, "learner")
        g.wait_for(lambda: obs.fitted_on == (0, 1, 2, 3) and obs.future is None, 30, "live fit on all policies")
        g.wait_for(lambda: rec.counts[TRAJECTORY_TOPIC] == 16, 10, "recorder")  # 4 policies x 4 chunks
    finally:
        g.close()
    return tmp


def test_bag_layout_and_summary(recorded):
    bag = recorded / "bag"
    assert (bag / "metadata.yaml").exists() and list(bag.glob("*.mcap"))
    s = bag_summary(str(bag))
    assert s["topics"][TRAJECTORY_TOPIC] == 16 and s["topics"]["lfl/learner_progress"] == 4
    assert s["topics"]["lfl/reward_model"] >= 1
    (run,) = s["runs"]
    assert {k: v for (r, k), v in s["steps_per_policy"].items()} == {0: 1000, 1: 1000, 2: 1000, 3: 1000}
    out = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import info_main; info_main()",
                          str(bag)], capture_output=True, text=True, check=True)  # fmt: skip
    assert f"run {run}: 16 chunks, policies 0..3 (4), 4000 steps" in out.stdout


def test_offline_observer_is_bit_identical_to_live(recorded, tmp_path):
    header_path = offline_observer(str(recorded / "bag"), str(tmp_path / "offline"), env_id="gridworld")
    offline, weights, _ = load_checkpoint(header_path)
    live, live_weights, _ = load_checkpoint(latest_checkpoint(recorded / "live" / "checkpoints"))
    assert live.policy_indices == offline.policy_indices == [0, 1, 2, 3]
    assert weights == live_weights and offline.sha256 == live.sha256


@pytest.mark.slow
def test_offline_observer_takes_the_live_observers_params_file(recorded, tmp_path, capsys):
    """--params-file reads the observer section (node-only keys ignored), flags override it, and an
    unknown key is refused with the file's name."""
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.nodes.bag_observer import main as observer_main

    params = tmp_path / "params.yaml"
    params.write_text("observer:\n  ros__parameters:\n    env_id: gridworld\n    output_dir: out/x\n"
                      "    fit_every: 4\n    window: 3\n    policy_prior: 0.5\n    reward_ridge: 1\n")  # fmt: skip
    bag = str(recorded / "bag")

    def sha(out, *flags):
        observer_main([bag, "--out", str(tmp_path / out), "--params-file", str(params), *flags])
        return load_checkpoint(tmp_path / out / "checkpoints" / "reward_v0001.json")[0]

    from_file = sha("file")
    assert "warning: window 3: fitting on the last 3 of 4 complete policies; policies 0 left out" in (
        capsys.readouterr().err)  # fmt: skip
    tab = TabularAlgorithm1Config(policy_prior=0.5, reward_ridge=1.0)
    ref = load_checkpoint(offline_observer(bag, str(tmp_path / "ref"), window=3, env_id="gridworld", tabular=tab))[0]
    assert from_file.policy_indices == [1, 2, 3] and from_file.sha256 == ref.sha256
    overridden = sha("flag", "--policy-prior", "0.1", "--window", "0")
    default = load_checkpoint(offline_observer(bag, str(tmp_path / "d"), env_id="gridworld",
                                               tabular=TabularAlgorithm1Config(reward_ridge=1.0)))[0]  # fmt: skip
    assert overridden.sha256 == default.sha256 != from_file.sha256

    params.write_text("observer:\n  ros__parameters:\n    min_policies: 5\n")  # the bag has 4
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_observer import main; main()",
                        bag, "--out", str(tmp_path / "few"), "--params-file", str(params)], capture_output=True,
                       text=True)  # fmt: skip
    assert r.returncode == 1 and "at least 5 policies, found 4" in r.stderr and not (tmp_path / "few").exists()
    plain = load_checkpoint(offline_observer(bag, str(tmp_path / "plain"), env_id="gridworld"))[0]
    assert sha("four", "--min-policies", "4").sha256 == plain.sha256  # a flag overrides the file

    bad = {"observer:\n  ros__parameters:\n    polcy_prior: 0.5\n": "polcy_prior",  # a typo
           "learner:\n  ros__parameters:\n    seed: 1\n": "no 'observer'",  # another node's file
           "observer:\n  ros__parameters:\n    window: 2.5\n": "window must be a int",  # ROS refuses it too
           "observer: [1\n": "cannot read"}  # fmt: skip
    main = "from lfl_nodes.nodes.bag_observer import main; main()"
    for text, problem in bad.items():
        params.write_text(text)
        r = subprocess.run([sys.executable, "-c", main, bag, "--out", str(tmp_path / "bad"), "--params-file",
                            str(params)], capture_output=True, text=True)  # fmt: skip
        assert r.returncode == 2 and f"error: {params}: " in r.stderr and problem in r.stderr, (text, r.stderr)
        assert "Traceback" not in r.stderr and not (tmp_path / "bad").exists()


@pytest.mark.parametrize("flags, problem", [
    (["--alpha-m", "-1"], "alpha_m must be > 0"),
    (["--neural-entropy-coef", "-1"], "entropy_coef"),
    (["--window", "-1"], "--window must be >= 0"),
    (["--window", "1"], "--window must be 0 (all) or >= 2, got 1"),
    (["--env-id", "NoSuch-v0"], "env_id 'NoSuch-v0' is neither gridworld nor a registered"),
    (["--max-chunk-bytes", "0"], "max_chunk_bytes must be >= 1"),
    (["--params-file", "{tmp}/missing.yaml"], "missing.yaml: params file not found"),
    (["--params-file", "{tmp}/typo.yaml"], "unknown observer parameter(s) polcy_prior"),
    (["--params-file", "{tmp}/range.yaml"], "alpha_m must be > 0"),
    (["--out", "{tmp}"], "output directory exists"),
])  # fmt: skip
def test_bag_observer_usage_errors_are_one_line_and_exit_2(tmp_path, flags, problem):
    """Bad usage (a value out of range, a params file that cannot be used, an existing output) is one
    line on stderr and exit 2, before the bag is read (here there is none); bad data stays exit 1."""
    (tmp_path / "typo.yaml").write_text("observer:\n  ros__parameters:\n    polcy_prior: 0.5\n")
    (tmp_path / "range.yaml").write_text("observer:\n  ros__parameters:\n    alpha_m: -1.0\n")
    argv = [str(tmp_path / "no_bag"), "--out", str(tmp_path / "out"), *(f.format(tmp=tmp_path) for f in flags)]
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_observer import main; main()", *argv],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1 and problem in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_bag_observer_on_a_bag_that_is_not_there_exits_1(tmp_path):
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_observer import main; main()",
                        str(tmp_path / "no_bag"), "--out", str(tmp_path / "out")], capture_output=True,
                       text=True)  # fmt: skip
    assert r.returncode == 1 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()  # bad data: exit 1


def test_bag_observer_refuses_chunks_over_its_size_limits_before_any_fit(tmp_path):
    """A bag of two complete policies with num_states 20000 (a 1.4 KB chunk whose tabular fit would
    allocate 12 GiB): bag_observer drops each as too_large and refuses, exit 1, with one error line;
    --max-states lets them in and the fit refuses up front (max_fit_mib), still exit 1."""
    from rclpy.serialization import serialize_message

    from lfl_nodes.core.trajectory import Trajectory
    from lfl_nodes.nodes.bag_io import BagWriter
    from lfl_nodes.nodes.conversions import trajectory_to_chunks

    with BagWriter(tmp_path / "big") as w:
        for k in range(2):
            s = np.full((40, 1), 19_999, np.float32)
            t = Trajectory(s, s, np.zeros((40, 1), np.float32), np.zeros(40, bool), np.zeros(40, bool),
                           policy_index=k, num_states=20_000, num_actions=4)  # fmt: skip
            for m in trajectory_to_chunks(t, "big-run", 40):
                w.write(TRAJECTORY_TOPIC, k, serialize_message(m))
    main = "from lfl_nodes.nodes.bag_observer import main; main()"
    for flags, problem in (([], "found 0 (chunks dropped: too_large 2)"),
                           (["--max-states", "20000"], "20000 states x 4 actions and 1 improvements")):  # fmt: skip
        r = subprocess.run([sys.executable, "-c", main, str(tmp_path / "big"), "--out", str(tmp_path / "out"),
                            *flags], capture_output=True, text=True)  # fmt: skip
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
        assert r.returncode == 1 and len(errors) == 1 and problem in errors[0], r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()
        others = [ln for ln in r.stderr.splitlines() if not ln.startswith("error: ")]
        assert all(ln.startswith("dropped chunk: too_large: num_states: 20000 is over") for ln in others), others
    assert "max_fit_mib 1024" in errors[0]


def test_replay_into_live_observer_gives_the_same_model(recorded, graph, tmp_path):
    header_path = offline_observer(str(recorded / "bag"), str(tmp_path / "offline"), env_id="gridworld")
    offline, _, _ = load_checkpoint(header_path)
    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path / "o"))))
    replay = graph.add(BagReplay(context=graph.context, parameter_overrides=overrides(bag=str(recorded / "bag"))))
    graph.wait_for(lambda: replay.done, 30, "replay")
    graph.wait_for(lambda: obs.fitted_on == (0, 1, 2, 3) and obs.future is None, 30, "fit on replayed data")
    replayed, _, _ = load_checkpoint(latest_checkpoint(tmp_path / "o" / "checkpoints"))
    assert replayed.sha256 == offline.sha256


def test_replay_window_by_policy_index(recorded, graph, tmp_path):
    params = overrides(output_dir=str(tmp_path / "o"), fit_every=0)
    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=params))
    replay = graph.add(BagReplay(context=graph.context, parameter_overrides=overrides(
        bag=str(recorded / "bag"), start_policy=1, stop_policy=2)))  # fmt: skip
    graph.wait_for(lambda: replay.done, 30, "replay")
    graph.wait_for(lambda: obs.buffer.complete_policies() == [1, 2], 10, "policies 1 and 2 only")


def test_replay_of_chosen_topics_only(recorded, graph):
    """topics: only trajectory chunks (of policies 1 and 2) go out, no recorded models or progress."""
    replay = graph.add(BagReplay(context=graph.context, parameter_overrides=overrides(
        bag=str(recorded / "bag"), topics=TRAJECTORY_TOPIC, start_policy=1, stop_policy=2,
        wait_for_subscribers=0)))  # fmt: skip
    graph.wait_for(lambda: replay.done, 30, "replay")
    assert replay.sent == 8 and set(replay.pubs) == {TRAJECTORY_TOPIC}  # 2 policies x 4 chunks


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_replay_at_the_recorded_rate_on_a_remapped_topic(recorded, graph, tmp_path, rate):
    """rate: message i goes out no earlier than (t_i - t_0) / rate after the first; -r remaps the topic."""
    import time

    import rclpy

    from lfl_msgs.msg import TrajectoryChunk
    from lfl_nodes.nodes.bag_io import BagWriter
    from lfl_nodes.nodes.common import TRAJECTORY_QOS

    gap_s, chunks = 0.2, list(read_bag(recorded / "bag", [TRAJECTORY_TOPIC]))[:6]
    bag = tmp_path / "spaced"
    with BagWriter(bag) as w:
        for i, m in enumerate(chunks):
            w.write(TRAJECTORY_TOPIC, 10**9 + int(i * gap_s * 1e9), m.raw)
    arrivals, original = [], []
    sub = graph.add(rclpy.create_node("sub", context=graph.context))
    sub.create_subscription(TrajectoryChunk, "replayed", lambda _: arrivals.append(time.monotonic()), TRAJECTORY_QOS)
    sub.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, original.append, TRAJECTORY_QOS)
    replay = graph.add(BagReplay(context=graph.context, cli_args=["--ros-args", "-r", f"{TRAJECTORY_TOPIC}:=replayed"],
                                 parameter_overrides=overrides(bag=str(bag), rate=rate)))  # fmt: skip
    graph.wait_for(lambda: replay.done and len(arrivals) == len(chunks), 30, "replay")
    assert replay.pubs[TRAJECTORY_TOPIC].topic_name == "/replayed" and not original
    # A lower bound only, from the replay's own start (same clock, same process): under load a
    # message can arrive late, never before it was due.
    for i, t in enumerate(arrivals):
        assert t - replay.t0 >= i * gap_s / rate - 1e-3, (i, t - replay.t0)


def test_replay_of_a_bad_bag_is_one_clear_error(recorded, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(recorded / "bag", bag)
    (bag / "metadata.yaml").unlink()
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import replay_main; replay_main()",
                        "--ros-args", "-p", f"bag:={bag}"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 1 and f"error: {bag}: missing metadata.yaml" in r.stderr and "Traceback" not in r.stderr


def test_independent_mcap_reader_decodes_everything(recorded):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = recorded / "bag"
    ours = list(read_bag(bag))
    (mcap_file,) = bag.glob("*.mcap")
    with open(mcap_file, "rb") as f:
        theirs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(theirs) == len(ours)
    for m, (schema, channel, message, decoded) in zip(ours, theirs, strict=True):
        assert channel.topic == m.topic and schema.name == m.msgtype and message.log_time == m.timestamp
        _assert_same_message(decoded, m.decode(bag), m.msgtype)


def _assert_same_message(theirs, mine, where: str) -> None:
    """Every field, recursively (header.stamp included): arrays by value and dtype-exact."""
    import dataclasses

    fields = [f.name for f in dataclasses.fields(mine) if not f.name.startswith("__")]  # not __msgtype__
    assert fields, where
    for name in fields:
        a, b = getattr(theirs, name), getattr(mine, name)
        if dataclasses.is_dataclass(b):
            _assert_same_message(a, b, f"{where}.{name}")
        elif isinstance(b, np.ndarray):
            a = np.frombuffer(a, b.dtype) if isinstance(a, bytes | bytearray) else np.asarray(a, b.dtype)
            assert a.shape == b.shape and np.array_equal(a, b), f"{where}.{name}"
        else:
            assert a == b or (isinstance(b, float) and np.isnan(a) and np.isnan(b)), (f"{where}.{name}", a, b)


def _expect_refusal(bag, tmp_path, problem, names_storage_file=True):
    """Refused with the problem, naming the storage file (the bag directory where there is none)."""
    out = tmp_path / "out"
    with pytest.raises(BagError, match=problem) as e:
        offline_observer(str(bag), str(out))
    named = next(bag.glob("*.mcap")) if names_storage_file else bag
    assert str(e.value).startswith(f"{named}: ")
    assert not out.exists() and not list(tmp_path.glob(".bag_observer*"))  # no partial output
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_observer import main; main()",
                        str(bag), "--out", str(out)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode != 0 and f"error: {named}: " in r.stderr and not out.exists()


def test_truncated_bag_is_refused(recorded, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(recorded / "bag", bag)
    (mcap_file,) = bag.glob("*.mcap")
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: len(data) // 2])
    _expect_refusal(bag, tmp_path, "truncated|unreadable")


def test_bag_without_metadata_is_refused(recorded, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(recorded / "bag", bag)
    (bag / "metadata.yaml").unlink()
    _expect_refusal(bag, tmp_path, "missing metadata.yaml", names_storage_file=False)


def test_unknown_message_type_is_refused(tmp_path):
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("int32 x", "foreign_msgs/msg/Thing"))
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/thing", "foreign_msgs/msg/Thing", typestore=store)
        Thing = store.types["foreign_msgs/msg/Thing"]
        w.write(c, 1, store.serialize_cdr(Thing(x=3), "foreign_msgs/msg/Thing"))
    _expect_refusal(bag, tmp_path, "unknown message type")


def test_message_that_does_not_decode_is_refused(tmp_path):
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection(TRAJECTORY_TOPIC, "lfl_msgs/msg/TrajectoryChunk", typestore=lfl_typestore())
        w.write(c, 1, b"\x00\x01\x00\x00garbage")
    _expect_refusal(bag, tmp_path, "does not decode")


def test_a_message_recorded_with_an_older_definition_is_named_as_such(tmp_path):
    # LearnerProgress before it carried the mean-action score: its bytes are 8 shorter.
    from lfl_nodes.nodes.bag_io import installed_msgdef

    msgtype = "lfl_msgs/msg/LearnerProgress"
    current = installed_msgdef(msgtype).split("=" * 80)[0]
    assert "mean_action_return_mean" in current
    old = get_typestore(Stores.ROS2_JAZZY)
    old.register(get_types_from_msg(current.replace("float64 mean_action_return_mean\n", ""), msgtype))
    Header, Time = old.types["std_msgs/msg/Header"], old.types["builtin_interfaces/msg/Time"]
    msg = old.types[msgtype](header=Header(stamp=Time(sec=1, nanosec=0), frame_id=""), run_id="r", env_id="Hopper-v5",
                             policy_index=3, env_steps=5, return_mean=1.5, return_std=0.1, num_episodes=10,
                             steps_per_second=100.0)  # fmt: skip
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("lfl/learner_progress", msgtype, typestore=old)
        w.write(c, 1, old.serialize_cdr(msg, msgtype))
    (m,) = read_bag(bag)
    with pytest.raises(BagError, match="recorded with another definition of lfl_msgs/msg/LearnerProgress"):
        m.decode(bag)
    with pytest.raises(BagError, match="message 0 .*recorded with another definition"):  # refused, not a crash
        offline_observer(str(bag), str(tmp_path / "out"), env_id="Hopper-v5")
    # A bag this installation writes carries the definition it decodes with.
    from lfl_nodes.nodes.bag_io import BagWriter

    with BagWriter(tmp_path / "new") as w:
        w.write("lfl/learner_progress", 1, bytes(old.serialize_cdr(msg, msgtype)) + bytes(8))
    (m,) = read_bag(tmp_path / "new")
    assert m.msgdef == installed_msgdef(msgtype) and m.decode(tmp_path / "new").env_id == "Hopper-v5"


MUJOCO_ENV = "InvertedPendulum-v5"
TINY_ALG1 = {"policy_steps": 30, "reward_init_steps": 30, "consistency_steps": 30}


@pytest.fixture(scope="module")
def recorded_mujoco(tmp_path_factory):
    """A small live MuJoCo run (PPO learner node, 3 policies) recorded, with the live neural observer."""
    from conftest import InProcessGraph, _next_domain_id

    tmp = tmp_path_factory.mktemp("recorded_mujoco")
    g = InProcessGraph(_next_domain_id())
    try:
        rec = g.add(BagRecorder(context=g.context, parameter_overrides=overrides(output=str(tmp / "bag"))))
        obs = g.add(
            ObserverNode(
                context=g.context,
                parameter_overrides=overrides(
                    env_id=MUJOCO_ENV, output_dir=str(tmp / "live"), **{f"neural_{k}": v for k, v in TINY_ALG1.items()}
                ),
            )
        )
        learner = g.add(
            LearnerNode(
                context=g.context,
                parameter_overrides=overrides(
                    env_id=MUJOCO_ENV,
                    num_envs=2,
                    num_steps=256,
                    num_minibatches=2,
                    num_updates=3,
                    wait_for_subscribers=2,
                ),
            )
        )
        g.wait_for(lambda: learner.done, 240, "learner")
        g.wait_for(lambda: obs.fitted_on == (0, 1, 2) and obs.future is None, 120, "live fit on all policies")
        g.wait_for(lambda: rec.counts[TRAJECTORY_TOPIC] == 3, 10, "recorder")
    finally:
        g.close()
    return tmp


def test_mujoco_bag_offline_observer_is_bit_identical_to_live(recorded_mujoco, tmp_path):
    from lfl_nodes.core.algorithm1 import Algorithm1Config

    bag = recorded_mujoco / "bag"
    s = bag_summary(str(bag))
    assert {k: v for (r, k), v in s["steps_per_policy"].items()} == {0: 256, 1: 256, 2: 256}
    header_path = offline_observer(str(bag), str(tmp_path / "offline"), env_id=MUJOCO_ENV,
                                   neural=Algorithm1Config(**TINY_ALG1))  # fmt: skip
    offline, weights, policy = load_checkpoint(header_path)
    live, live_weights, live_policy = load_checkpoint(latest_checkpoint(recorded_mujoco / "live" / "checkpoints"))
    assert live.policy_indices == offline.policy_indices == [0, 1, 2]
    assert offline.architecture["kind"] == "gaussian_log_density" and offline.architecture["obs_dim"] == 4
    assert weights == live_weights and policy == live_policy and offline.sha256 == live.sha256
    # Without env_id the env is the one the bag's learner reported; another one is refused.
    auto = load_checkpoint(offline_observer(str(bag), str(tmp_path / "auto"), neural=Algorithm1Config(**TINY_ALG1)))[0]
    assert auto.env_id == MUJOCO_ENV and auto.sha256 == offline.sha256
    with pytest.raises(BagError, match=f"Hopper-v5' given, but the bag's learner ran '{MUJOCO_ENV}'"):
        offline_observer(str(bag), str(tmp_path / "wrong"), env_id="Hopper-v5", neural=Algorithm1Config(**TINY_ALG1))
    assert not (tmp_path / "wrong").exists()
    # The rival reward learner from the same bag, through the CLI: a T-REX model with Algorithm 1's clone.
    from lfl_nodes.nodes.bag_observer import main as bag_observer

    bag_observer([str(bag), "--out", str(tmp_path / "trex"), "--env-id", MUJOCO_ENV, "--algorithm", "trex_time",
                  "--trex-pairs", "40", "--trex-steps", "3", *[f"--neural-{k.replace('_', '-')}={v}"
                                                             for k, v in TINY_ALG1.items()]])  # fmt: skip
    trex, _, trex_policy = load_checkpoint(tmp_path / "trex" / "checkpoints" / "reward_v0001.json")
    assert trex.architecture["kind"] == "trex_state" and trex.architecture["trex"]["pairs"] == 40
    assert trex_policy and trex.policy_indices == [0, 1, 2]


def test_sqlite3_recording_of_a_replay_keeps_every_message(recorded, graph, tmp_path):
    """bag_replay -> bag_record (sqlite3, closed cleanly): the same messages byte for byte, in order.
    The recorder is created here and spun by the graph's thread (sqlite3 objects are thread-bound)."""
    out = tmp_path / "sqlite"
    rec = graph.add(BagRecorder(context=graph.context, parameter_overrides=overrides(output=str(out),
                                                                                     storage="sqlite3")))  # fmt: skip
    replay = graph.add(BagReplay(context=graph.context, parameter_overrides=overrides(
        bag=str(recorded / "bag"), topics=TRAJECTORY_TOPIC)))  # fmt: skip
    graph.wait_for(lambda: replay.done and rec.counts[TRAJECTORY_TOPIC] == 16, 30, "replay recorded")
    rec.close()
    assert (out / "metadata.yaml").exists() and list(out.glob("*.db3")) and not list(out.glob("*.mcap"))
    source = [m.raw for m in read_bag(recorded / "bag", [TRAJECTORY_TOPIC])]
    assert [m.raw for m in read_bag(out)] == source
    _, weights, _ = load_checkpoint(offline_observer(str(out), str(tmp_path / "o1"), env_id="gridworld"))
    _, reference, _ = load_checkpoint(latest_checkpoint(recorded / "live" / "checkpoints"))
    assert weights == reference


def test_recorder_stops_when_its_writer_fails_and_ignores_messages_after_close(graph, tmp_path, monkeypatch, capfd):
    from lfl_nodes.nodes import bag_io

    ok = BagRecorder(context=graph.context, parameter_overrides=overrides(output=str(tmp_path / "ok")))
    ok.close()
    ok._write(TRAJECTORY_TOPIC, b"late")  # after close: ignored, not counted, no error
    ok.close()  # idempotent
    assert not ok.counts and (tmp_path / "ok" / "metadata.yaml").exists()

    def disk_full(self, *a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bag_io.BagWriter, "write", disk_full)
    rec = graph.add(BagRecorder(context=graph.context, parameter_overrides=overrides(output=str(tmp_path / "full"))))
    rec._write(TRAJECTORY_TOPIC, b"x")
    graph.wait_for(lambda: rec.done, 10, "the recorder to stop")
    rec._write(TRAJECTORY_TOPIC, b"y")
    assert rec.exit_code == 1 and "No space left" in rec.failed and rec.counts[TRAJECTORY_TOPIC] == 1
    rec.close()
    err = capfd.readouterr().err
    assert "bag writer failed, recording stopped: OSError" in err and "is incomplete" in err


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_killed_recorder_bag_is_recovered(recorded, graph, processes, tmp_path, storage):
    """SIGKILL skips close(): no metadata.yaml, no MCAP summary, no sqlite commit. What the recorder
    flushed before the kill comes back with bag_recover, and gives the same reward model."""
    from lfl_nodes.nodes.bag_recovery import recover_bag

    bag = tmp_path / "killed"
    rec = processes.start([sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import record_main; record_main()",
                           "--ros-args", "-p", f"output:={bag}", "-p", f"storage:={storage}",
                           "-p", "flush_period:=0.2"], "bag_record")  # fmt: skip
    processes.wait_for_line(rec, "recording")
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        learner="spi", seed=0, chunk_steps=300, wait_for_subscribers=1)))  # fmt: skip
    graph.wait_for(lambda: learner.done, 60, "learner")

    def flushed() -> bool:  # everything published has reached the disk
        probe = tmp_path / "probe"
        shutil.rmtree(probe, ignore_errors=True)
        recover_bag(bag, probe, storage)
        return sum(m.topic == TRAJECTORY_TOPIC for m in read_bag(probe)) == 16

    graph.wait_for(flushed, 30, "recorder flushed 16 trajectory chunks")
    rec.kill()
    rec.wait()
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match="bag_recover"):
        list(read_bag(bag))

    out = tmp_path / "recovered"
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_tools import recover_main; recover_main()",
                        str(bag), "--out", str(out), "--storage", storage], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = bag_summary(str(out))
    assert s["topics"][TRAJECTORY_TOPIC] == 16 and s["topics"]["lfl/learner_progress"] == 4
    _, weights, _ = load_checkpoint(offline_observer(str(out), str(tmp_path / "o1"), env_id="gridworld"))
    _, reference, _ = load_checkpoint(offline_observer(str(recorded / "bag"), str(tmp_path / "o2"), env_id="gridworld"))
    assert weights == reference
    with pytest.raises(BagError, match="output exists"):  # never overwrites
        recover_bag(bag, out, storage)


def test_recover_refuses_a_directory_without_storage(tmp_path):
    from lfl_nodes.nodes.bag_recovery import recover_bag

    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no storage file") as e:
        recover_bag(tmp_path / "empty", tmp_path / "out")
    assert str(tmp_path / "empty") in str(e.value) and not (tmp_path / "out").exists()


def test_bag_info_into_a_closed_pipe_is_quiet(recorded):
    read, write = os.pipe()
    os.close(read)  # the reader left (bag_info | head)
    main = "from lfl_nodes.nodes.bag_tools import info_main; info_main()"
    r = subprocess.run([sys.executable, "-c", main, str(recorded / "bag")], stdout=write, stderr=subprocess.PIPE,
                       text=True, timeout=60)  # fmt: skip
    os.close(write)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr


def test_bag_export_import_round_trip_is_bit_identical(recorded, tmp_path):
    from lfl_nodes.nodes.bag_convert import export_bag, import_arrays, load_npz

    first = export_bag(recorded / "bag", tmp_path / "a")
    assert [f.name for f in first] == [f"p{k:06d}_e000.npz" for k in range(4)]
    n = import_arrays(tmp_path / "a", tmp_path / "bag2", "imported-run", chunk_steps=300)
    assert n == sum(-(-load_npz(f).num_steps // 300) for f in first)  # 300-step chunks
    again = export_bag(tmp_path / "bag2", tmp_path / "b")
    for f, g in zip(first, again, strict=True):
        with np.load(f) as x, np.load(g) as y:
            assert sorted(x.files) == sorted(y.files)
            assert all(x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes() for k in x.files), f.name
    # The imported bag is a dataset like any other: the offline observer fits on it. It has no
    # learner_progress: discrete trajectories are the grid world's, continuous ones need --env-id.
    assert load_checkpoint(offline_observer(str(tmp_path / "bag2"), str(tmp_path / "fit")))[0].env_id == "gridworld"
    with pytest.raises(BagError, match=r"\(1, 1, 25, 4\), InvertedPendulum-v5 has \(4, 1, 0, 0\)"):  # as live
        offline_observer(str(tmp_path / "bag2"), str(tmp_path / "fit2"), env_id="InvertedPendulum-v5")
    assert not (tmp_path / "fit2").exists()


def test_bag_import_refuses_bad_arrays_naming_the_file(tmp_path):
    from lfl_nodes.nodes.bag_convert import import_arrays

    src = tmp_path / "src"
    src.mkdir()
    np.savez(src / "p000000_e000.npz", observations=np.zeros((3, 2), np.float32))
    with pytest.raises(BagError, match="missing arrays") as e:
        import_arrays(src, tmp_path / "bag", "run")
    assert "p000000_e000.npz" in str(e.value) and not (tmp_path / "bag").exists()
    t = {k: np.zeros((3, 2), np.float32) for k in ("observations", "next_observations", "actions")}
    t["observations"][0, 0] = np.nan
    np.savez(src / "p000000_e000.npz", **t, terminated=np.zeros(3, bool), truncated=np.zeros(3, bool), policy_index=0)
    with pytest.raises(BagError, match="NaN"):
        import_arrays(src, tmp_path / "bag", "run")
    np.savez(
        src / "p000000_e000.npz",
        **{**t, "observations": np.array([object()], dtype=object)},
        terminated=np.zeros(3, bool),
        truncated=np.zeros(3, bool),
        policy_index=0,
    )
    with pytest.raises(BagError, match="not a trajectory file"):  # never unpickled
        import_arrays(src, tmp_path / "bag", "run")


def _write_npz(path, **extra):
    """A valid schema file of 3 continuous steps; ``extra`` replaces or adds arrays."""
    t = {k: np.zeros((3, 2), np.float32) for k in ("observations", "next_observations", "actions")}
    np.savez(path, **{**t, "terminated": np.zeros(3, bool), "truncated": np.zeros(3, bool), "policy_index": 0, **extra})


def test_bag_import_refuses_a_damaged_npz_or_a_non_scalar_index_naming_the_file(tmp_path):
    from lfl_nodes.nodes.bag_convert import import_arrays, load_npz

    src = tmp_path / "src"
    src.mkdir()
    f = src / "p000000_e000.npz"
    _write_npz(f)
    whole = f.read_bytes()
    f.write_bytes(whole[: len(whole) // 2])  # truncated: no zip directory
    with pytest.raises(BagError, match="not a trajectory file.*BadZipFile") as e:
        import_arrays(src, tmp_path / "bag", "run")
    assert "p000000_e000.npz" in str(e.value) and not (tmp_path / "bag").exists()
    damaged = bytearray(whole)
    damaged[whole.index(b"\x93NUMPY") + 140] ^= 0xFF  # a byte of the observations: the member's CRC no longer matches
    f.write_bytes(bytes(damaged))
    with pytest.raises(BagError, match=r"p000000_e000\.npz: not a trajectory file.*CRC"):
        load_npz(f)
    _write_npz(f, policy_index=np.array([1, 2]))
    with pytest.raises(BagError, match=r"p000000_e000\.npz: policy_index must be a scalar, got shape \(2,\)"):
        load_npz(f)
    _write_npz(f, env_index=np.float64(1.5))
    with pytest.raises(BagError, match="env_index must be an integer"):
        load_npz(f)
    _write_npz(f, obs_count=np.float64(np.nan))
    with pytest.raises(BagError, match="obs_count: must be finite"):
        load_npz(f)


def test_bag_import_with_a_bad_second_input_or_a_failed_write_leaves_no_bag(tmp_path, monkeypatch):
    from lfl_nodes.nodes import bag_convert

    src, out = tmp_path / "src", tmp_path / "bag"
    src.mkdir()
    _write_npz(src / "p000000_e000.npz")
    _write_npz(src / "p000001_e000.npz", policy_index=1, obs_count=-1.0)
    with pytest.raises(BagError, match=r"p000001_e000\.npz: .*obs_count"):
        bag_convert.import_arrays(src, out, "run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]  # no bag, no temporary directory
    _write_npz(src / "p000001_e000.npz", policy_index=0)  # the same (policy, env) as the first
    with pytest.raises(BagError, match=r"p000001_e000\.npz: policy 0 env 0 is also in p000000_e000\.npz"):
        bag_convert.import_arrays(src, out, "run")
    _write_npz(src / "p000001_e000.npz", policy_index=1)
    real, calls = bag_convert.trajectory_to_chunks, []

    def fail_on_the_second(t, *a):  # a failure while the bag is being written
        calls.append(t.policy_index)
        if len(calls) == 2:
            raise OSError("No space left on device")
        return real(t, *a)

    monkeypatch.setattr(bag_convert, "trajectory_to_chunks", fail_on_the_second)
    with pytest.raises(BagError, match=f"{out}: cannot write the bag .*No space left"):
        bag_convert.import_arrays(src, out, "run")
    assert calls == [0, 1] and sorted(p.name for p in tmp_path.iterdir()) == ["src"]
    monkeypatch.undo()
    assert bag_convert.import_arrays(src, out, "run") == 2 and len(list(read_bag(out))) == 2
    with pytest.raises(BagError, match="output exists"):  # never written into
        bag_convert.import_arrays(src, out, "run")


def test_every_chunk_carries_a_crc_and_a_changed_byte_is_refused(recorded, tmp_path):
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    bag = tmp_path / "bag"
    shutil.copytree(recorded / "bag", bag)
    (mcap,) = bag.glob("*.mcap")
    with mcap.open("rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    raw = next(m.raw for m in read_bag(bag, [TRAJECTORY_TOPIC]))
    data = bytearray(mcap.read_bytes())
    at = data.find(raw[-64:-32])  # inside a recorded chunk's observations
    assert at > 0
    data[at] ^= 0x01
    mcap.write_bytes(bytes(data))
    with mcap.open("rb") as f:  # where the changed chunk starts, from the file's own chunk index
        index = make_reader(f).get_summary().chunk_indexes
    (start,) = [c.chunk_start_offset for c in index if 0 <= at - c.chunk_start_offset < c.chunk_length]
    with pytest.raises(BagError, match=f"{mcap.name}.*(?i:crc|checksum)") as e:
        list(read_bag(bag))
    assert f"the chunk at byte {start} " in str(e.value) and "\n" not in str(e.value), e.value
    from lfl_nodes.nodes.bag_recovery import recover_bag

    (bag / "metadata.yaml").unlink()  # as a killed recording leaves it: recovery checks the CRCs too
    with pytest.raises(BagError, match=f"{mcap.name}: a chunk fails its CRC"):
        recover_bag(bag, tmp_path / "recovered")
    assert not (tmp_path / "recovered").exists()


def test_a_sqlite3_bag_carries_a_crc_per_message_and_a_changed_value_is_refused(tmp_path):
    """rosbag2's sqlite3 schema has no checksum: BagWriter adds the CRC32 of each message's data in a
    table of its own. A float changed inside a message (the bag still decodes) is refused, naming the
    file and the message's id; a bag without that table (another recorder's) is read as it is."""
    import sqlite3

    from rclpy.serialization import serialize_message

    from lfl_nodes.core.trajectory import Trajectory
    from lfl_nodes.nodes.bag_io import BagWriter, decoded_messages
    from lfl_nodes.nodes.conversions import trajectory_to_chunks

    rng = np.random.default_rng(0)
    x = lambda d: rng.standard_normal((300, d)).astype(np.float32)  # noqa: E731
    t = Trajectory(x(3), x(3), x(2), np.zeros(300, bool), np.zeros(300, bool), obs_mean=np.zeros(3), obs_var=np.ones(3))
    with BagWriter(tmp_path / "bag", "sqlite3") as w:
        for i, m in enumerate(trajectory_to_chunks(t, "r", 50)):
            w.write(TRAJECTORY_TOPIC, i, serialize_message(m))
    assert len(list(decoded_messages(tmp_path / "bag"))) == 6
    (db,) = (tmp_path / "bag").glob("*.db3")
    con = sqlite3.connect(db)
    data = bytearray(con.execute("SELECT data FROM messages WHERE id = 4").fetchone()[0])
    data[200] ^= 0x01  # inside its observations: it still decodes
    con.execute("UPDATE messages SET data = ? WHERE id = 4", (bytes(data),))
    con.commit()
    con.close()
    with pytest.raises(BagError, match=f"{db.name}: unreadable: the message with id 4 .* fails its CRC") as e:
        list(read_bag(tmp_path / "bag"))
    assert "\n" not in str(e.value)
    from lfl_nodes.nodes.bag_recovery import recover_bag

    with pytest.raises(BagError, match=f"{db.name}: unreadable: the message with id 4 .* fails its CRC"):
        recover_bag(tmp_path / "bag", tmp_path / "recovered", "sqlite3")  # not rewritten with fresh CRCs
    assert not (tmp_path / "recovered").exists()
    shutil.copytree(tmp_path / "bag", tmp_path / "other")
    con = sqlite3.connect(tmp_path / "other" / db.name)
    con.execute("DROP TABLE lfl_message_crc")
    con.commit()
    con.close()
    assert len(list(decoded_messages(tmp_path / "other"))) == 6  # no CRCs to check: read as recorded


def test_every_bag_reader_refuses_a_bag_with_a_message_whose_cdr_does_not_decode(recorded, graph, processes,
                                                                                 tmp_path):  # fmt: skip
    """A corrupted CDR sequence length in the 6th message: bag_info, bag_replay, bag_observer and
    bag_export refuse the bag whole, exit 1 with one line naming the storage file and the message's
    offset, before anything is printed, published or written."""
    import struct

    from lfl_msgs.msg import TrajectoryChunk
    from lfl_nodes.nodes.bag_convert import export_bag
    from lfl_nodes.nodes.bag_io import BagWriter
    from lfl_nodes.nodes.common import TRAJECTORY_QOS

    messages = list(read_bag(recorded / "bag", [TRAJECTORY_TOPIC]))
    first = messages[5].decode(recorded / "bag")
    n = struct.pack("<I", int(first.num_steps) * int(first.obs_dim))
    bad = bytearray(messages[5].raw)
    at = bad.rfind(n)  # the length of one of its sequences
    bad[at : at + 4] = struct.pack("<I", 2**31)
    with BagWriter(tmp_path / "bad") as w:
        for i, m in enumerate(messages):
            w.write(m.topic, m.timestamp, bytes(bad) if i == 5 else m.raw)
    (mcap,) = (tmp_path / "bad").glob("*.mcap")
    problem = f"{mcap}: message 5 (a lfl_msgs/msg/TrajectoryChunk on {TRAJECTORY_TOPIC} at t="
    with pytest.raises(BagError, match="does not decode") as e:
        list(read_bag(tmp_path / "bad"))[5].decode(tmp_path / "bad")
    assert str(e.value).startswith(problem)
    with pytest.raises(BagError) as e:
        BagReplay(context=graph.context, parameter_overrides=overrides(bag=str(tmp_path / "bad")))
    assert str(e.value).startswith(problem)
    with pytest.raises(BagError, match="message 5 "):
        export_bag(tmp_path / "bad", tmp_path / "npz")
    assert not (tmp_path / "npz").exists()
    # The command lines: one line, exit 1; nothing reaches a subscriber of the live topic.
    received = []
    sub = graph.add(rclpy.create_node("bag_sub", context=graph.context))
    sub.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, received.append, TRAJECTORY_QOS)
    out = tmp_path / "offline"
    for name, code in (("bag_replay", "from lfl_nodes.nodes.bag_tools import replay_main; replay_main()"),
                       ("bag_info", "from lfl_nodes.nodes.bag_tools import info_main; info_main()"),
                       ("bag_observer", "from lfl_nodes.nodes.bag_observer import main; main()")):  # fmt: skip
        args = {
            "bag_replay": ["--ros-args", "-p", f"bag:={tmp_path / 'bad'}", "-p", "wait_for_subscribers:=0"],
            "bag_info": [str(tmp_path / "bad")],
            "bag_observer": [str(tmp_path / "bad"), "--out", str(out)],
        }[name]
        p = processes.start([sys.executable, "-c", code, *args], name)
        assert processes.wait(p, timeout=60) == 1, processes.log(p)
        lines = [ln for ln in processes.log(p).splitlines() if not ln.startswith("[lfl]")]
        assert lines == [lines[0]] and lines[0].startswith(f"error: {problem}"), (name, lines)
        assert "does not decode" in lines[0]
    assert not out.exists() and received == []


@pytest.mark.parametrize("point", ["receive:7", "store_chunk:7", "checkpoint:1"])
def test_an_observer_killed_anywhere_restarts_with_what_it_stored_and_ends_at_the_same_model(
    recorded, graph, processes, tmp_path, point
):
    """kill -9 (a failpoint, core/faults.py) as a chunk arrives, while a chunk is being stored and while
    a checkpoint is being written: the restarted observer keeps every chunk it had stored, uses and
    leaves no half-written file, never reuses a version, and once the bag is replayed again it fits
    the model of an observer that was never killed."""
    reference = load_checkpoint(offline_observer(str(recorded / "bag"), str(tmp_path / "ref")))[0]
    out = tmp_path / "o"
    argv = [sys.executable, "-c", "from lfl_nodes.nodes.observer import main; main()", "--ros-args",
            "-p", f"output_dir:={out}"]  # fmt: skip

    def replay_bag() -> None:
        replay = graph.add(BagReplay(context=graph.context, parameter_overrides=overrides(bag=str(recorded / "bag"))))
        graph.wait_for(lambda: replay.done, 60, "replay")

    processes.env["LFL_KILL_AT"] = point
    killed = processes.start(argv, "observer_killed")
    replay_bag()
    assert processes.wait(killed, 60) == -signal.SIGKILL, processes.log(killed)
    stored = {p.name for p in (out / "chunks").rglob("*.safetensors")}
    assert len(stored) == {"receive": 6, "store_chunk": 6}.get(point.split(":")[0], len(stored)) > 0
    assert list(out.rglob(".*.tmp")) or point.startswith("receive")  # a kill mid-write leaves its temporary

    # The dead reader stays matched until its lease runs out; a replay that started now would count it.
    probe = graph.add(rclpy.create_node("probe", context=graph.context))
    graph.wait_for(lambda: probe.count_subscribers(TRAJECTORY_TOPIC) == 0, 60, "the killed reader to expire")
    del processes.env["LFL_KILL_AT"]
    restarted = processes.start(argv, "observer_restarted")
    processes.wait_for_line(restarted, "restored")
    graph.wait_for(lambda: probe.count_subscribers(TRAJECTORY_TOPIC) == 1, 30, "the restarted observer")
    replay_bag()

    def final():
        heads = sorted((out / "checkpoints").glob("reward_v*.json"))
        return heads and load_checkpoint(heads[-1])[0].policy_indices == [0, 1, 2, 3]

    try:
        graph.wait_for(final, 60, "a fit on all four policies")
    except TimeoutError as e:
        raise TimeoutError(f"{e}:\n{processes.log(restarted)}") from None
    restarted.send_signal(signal.SIGINT)
    processes.wait(restarted, 30)
    log = processes.log(restarted)
    heads = sorted((out / "checkpoints").glob("reward_v*.json"))
    assert load_checkpoint(heads[-1])[0].sha256 == reference.sha256
    assert stored <= {p.name for p in (out / "chunks").rglob("*.safetensors")}  # nothing stored was lost
    assert not list(out.rglob(".*.tmp")) and "Traceback" not in log
    if point.startswith("checkpoint"):  # the half-written v1: its payloads quarantined, its number never reused
        quarantined = {p.name for p in (out / "quarantine").iterdir()}
        assert "reward_v0001" in log and "checkpoints_reward_v0001.safetensors" in quarantined
        assert not (out / "checkpoints" / "reward_v0001.json").exists() and heads[0].name == "reward_v0002.json"


def test_a_learner_killed_mid_publish_loses_only_what_was_never_acknowledged(graph, processes, tmp_path):
    """kill -9 of the learner as it publishes policy 1's second chunk: policy 0, acknowledged, is
    complete and stored; policy 1 stays partial and is never fitted; a new learner run is another run
    (refused and counted, the stored one kept), and nothing crashes."""
    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path / "o"))))
    argv = [sys.executable, "-c", "from lfl_nodes.nodes.learner import main; main()", "--ros-args",
            "-p", "learner:=spi", "-p", "seed:=0", "-p", "chunk_steps:=300",
            "-p", "wait_for_subscribers:=1"]  # fmt: skip
    processes.env["LFL_KILL_AT"] = "publish:6"
    killed = processes.start(argv, "learner_killed")
    assert processes.wait(killed, 60) == -signal.SIGKILL, processes.log(killed)
    graph.wait_for(lambda: obs.buffer.complete_policies() == [0], 10, "policy 0 complete")
    run = obs.buffer.run_id
    assert len(list((tmp_path / "o" / "chunks" / run).glob("p000000_*.safetensors"))) == 4
    assert obs.buffer.partial_policies() in ([], [1]) and obs.fitted_on == () and obs.future is None
    del processes.env["LFL_KILL_AT"]
    again = processes.start(argv, "learner_again")
    assert processes.wait(again, 60) == 0, processes.log(again)
    graph.wait_for(lambda: obs.buffer.rejected["foreign_run"] == 16, 10, "the new run's 16 chunks refused")
    assert obs.buffer.run_id == run and obs.buffer.complete_policies() == [0] and obs.fitted_on == ()


def test_a_continuous_learners_arrays_and_float64_statistics_round_trip_bit_identical(tmp_path):
    """The chunks carry a learner's normalisation statistics as float64: an import reads them as
    float64, not rounded to float32."""
    from lfl_nodes.nodes.bag_convert import export_bag, import_arrays

    rng = np.random.default_rng(0)
    src = tmp_path / "src"
    src.mkdir()
    for k in range(2):
        s = rng.standard_normal((70, 3)).astype(np.float32)
        ends = np.zeros(70, bool)
        ends[-1] = True
        np.savez(src / f"p{k:06d}_e002.npz", observations=s, next_observations=np.roll(s, -1, 0),
                 actions=rng.standard_normal((70, 2)).astype(np.float32), terminated=ends, truncated=np.zeros(70, bool),
                 policy_index=np.int64(k), env_index=np.int64(2), obs_mean=rng.standard_normal(3) / 3,
                 obs_var=rng.random(3) + 1 / 3, obs_count=np.float64(1234.5), num_states=np.int64(0),
                 num_actions=np.int64(0))  # fmt: skip
    import_arrays(src, tmp_path / "bag", "mine", chunk_steps=32)
    out = export_bag(tmp_path / "bag", tmp_path / "back")
    assert [f.name for f in out] == sorted(f.name for f in src.glob("*.npz"))
    for f in out:
        with np.load(src / f.name) as x, np.load(f) as y:
            assert sorted(x.files) == sorted(y.files)
            assert all(x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes() for k in x.files), f.name


@pytest.mark.parametrize("steps", [40, 41, 42, 43])
@pytest.mark.parametrize("run_id", ["r", "run", "abcde"])
def test_chunks_without_statistics_are_read_back_whatever_their_sizes(tmp_path, steps, run_id):
    """Fast CDR pads an empty float64 sequence (a chunk with no normalisation statistics) to 8
    bytes, depending on what precedes it; rosbags' decoder does not, and refuses about half of such
    messages. The readers fall back on rclpy's own deserialiser: every size round-trips."""
    from lfl_nodes.nodes.bag_convert import export_bag, import_arrays

    rng = np.random.default_rng(steps)
    src = tmp_path / "src"
    src.mkdir()
    for k in range(2):
        s = rng.integers(0, 25, (steps, 1)).astype(np.float32)
        np.savez(src / f"p{k:06d}_e000.npz", observations=s, next_observations=np.roll(s, -1, 0),
                 actions=rng.integers(0, 4, (steps, 1)).astype(np.float32), terminated=np.zeros(steps, bool),
                 truncated=np.zeros(steps, bool), policy_index=np.int64(k), num_states=np.int64(25),
                 num_actions=np.int64(4))  # fmt: skip
    import_arrays(src, tmp_path / "bag", run_id)
    out = export_bag(tmp_path / "bag", tmp_path / "back")
    for f in out:
        with np.load(src / f.name) as x, np.load(f) as y:
            assert all(x[k].tobytes() == y[k].tobytes() for k in x.files), f.name
