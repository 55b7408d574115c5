"""Fuzzing the door: random TrajectoryChunk messages (sizes, dims, strings, NaN/Inf, discrete
ranges) never crash the conversion, the buffer or a live observer; each is accepted or counted
as rejected by reason, and valid chunks are accepted exactly once. Mutated RewardModel messages
never crash the observer policy: each is refused and counted, and nothing starts training on it."""

import array
import hashlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfl_msgs.msg import TrajectoryChunk
from lfl_nodes.core.buffer import ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.trajectory import Trajectory, TrajectoryError
from lfl_nodes.nodes.conversions import chunk_to_trajectory, trajectory_to_chunks

U32 = 2**32 - 1
floats = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, 3.0]))


@st.composite
def chunks(draw):
    """A message whose every field is drawn independently: mostly inconsistent, sometimes valid."""
    m = TrajectoryChunk()
    m.run_id = draw(st.one_of(st.text(max_size=300), st.sampled_from(["run-a", "..", "../x", "a/b"])))
    for name in ("policy_index", "env_index", "chunk_index"):
        setattr(m, name, draw(st.one_of(st.integers(0, 4), st.just(U32))))
    m.last_chunk = draw(st.booleans())
    m.obs_dim, m.act_dim = draw(st.integers(0, 5)), draw(st.integers(0, 3))
    m.num_steps = draw(st.one_of(st.integers(0, 12), st.just(U32)))
    m.num_states, m.num_actions = draw(st.sampled_from([(0, 0), (5, 3), (U32, 2), (0, 4)]))
    n = lambda: draw(st.integers(0, 40))  # noqa: E731 (array lengths drawn apart from the header)
    for name in ("observations", "next_observations", "actions"):
        setattr(m, name, array.array("f", draw(st.lists(floats, min_size=0, max_size=40))[: n()]))
    for name in ("terminated", "truncated"):
        setattr(m, name, bytes(draw(st.lists(st.integers(0, 255), max_size=12))))
    m.obs_mean = draw(st.lists(st.floats(allow_nan=True), max_size=5))
    m.obs_var = draw(st.lists(st.floats(allow_nan=True), max_size=5))
    m.obs_count = draw(st.floats(allow_nan=True))
    return m


def valid_policy(k: int, run="run-a", steps=10) -> list[TrajectoryChunk]:
    rng = np.random.default_rng(k)
    x = lambda d: rng.standard_normal((steps, d)).astype(np.float32)  # noqa: E731
    t = Trajectory(x(3), x(3), x(2), np.zeros(steps, bool), np.zeros(steps, bool), policy_index=k)
    return trajectory_to_chunks(t, run, max_steps=4)


def feed(buf: TrajectoryBuffer, m: TrajectoryChunk) -> bool:
    try:
        buf.add(m.run_id, int(m.chunk_index), bool(m.last_chunk), chunk_to_trajectory(m))
        return True
    except TrajectoryError as e:
        buf.reject_malformed(e)
    except ChunkRejected:
        pass
    return False


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(chunks(), max_size=12), st.integers(0, 12))
def test_random_chunks_never_crash_and_are_all_accounted_for(junk, cut):
    buf = TrajectoryBuffer(dims=(3, 2, 0, 0))  # an observer of a 3-obs, 2-action env
    good = [m for k in (7, 8) for m in valid_policy(k)]
    stream = junk[:cut] + good + junk[cut:]  # the valid chunks in order, as reliable DDS delivers them
    took = [feed(buf, m) for m in stream]  # anything but an accept or a counted reject fails here
    assert sum(took) + sum(buf.rejected.values()) == len(stream) and buf.accepted_chunks == sum(took)
    junk_taken = sum(t for m, t in zip(stream, took, strict=True) if not any(m is g for g in good))
    if junk_taken == 0:  # nothing but junk was refused: every valid chunk accepted, exactly once
        assert sum(took) == len(good) and buf.complete_policies() == [7, 8]


@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))  # a node per example
@given(junk=st.lists(chunks(), min_size=10, max_size=20))
def test_a_live_observer_takes_random_chunks_without_a_crash(graph, tmp_path, junk):
    import rclpy

    from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC, overrides
    from lfl_nodes.nodes.observer import ObserverNode

    out = tmp_path / f"obs{len(graph.nodes)}"
    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id="gridworld", output_dir=str(out), fit_every=0)))  # fmt: skip
    node = graph.add(rclpy.create_node(f"fuzz_pub{len(graph.nodes)}", context=graph.context))
    pub = node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() >= 1, 10, "discovery")
    for m in junk:
        pub.publish(m)
    graph.wait_for(lambda: obs.buffer.accepted_chunks + sum(obs.buffer.rejected.values()) >= len(junk), 30,
                   "every message accounted for")  # fmt: skip
    # A continuous junk chunk can never be accepted by a grid-world observer, nor can most others.
    assert obs.buffer.accepted_chunks + sum(obs.buffer.rejected.values()) == len(junk)
    assert all(p.stat().st_size > 0 for p in (out / "chunks").rglob("*.safetensors"))  # only accepted ones stored
    assert len(list((out / "chunks").rglob("*.safetensors"))) == obs.buffer.accepted_chunks


def _valid_reward_model():
    """A RewardModel for InvertedPendulum-v5 (obs 4, act 1) as the observer publishes it."""
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.reward_fitting import fit_reward_model
    from lfl_nodes.nodes.conversions import reward_model_to_msg

    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    no = np.zeros(64, bool)
    trajs = [Trajectory(f32(64, 4), f32(64, 4), f32(64, 1), no, no, policy_index=k, obs_mean=np.zeros(4),
                        obs_var=np.ones(4), obs_count=1.0) for k in range(2)]  # fmt: skip
    header, weights, policy = fit_reward_model(trajs, "run", "InvertedPendulum-v5",
                                               neural=Algorithm1Config(policy_steps=2, reward_init_steps=2,
                                                                       consistency_steps=2))  # fmt: skip
    header.version = 1
    return reward_model_to_msg(header, weights, policy)


def _tensors_msg_bytes(tensors: dict) -> tuple[bytes, str]:
    from lfl_nodes.core.checkpoint import encode_tensors, sha256

    data = encode_tensors(tensors)
    return data, sha256(data)


@st.composite
def mutated_models(draw, base):
    """``base`` with one field broken the way a buggy or hostile publisher could."""
    import copy
    import json

    from safetensors.numpy import load

    m = copy.deepcopy(base)
    arch = json.loads(m.architecture_json)
    what = draw(st.sampled_from(["arch", "dims", "sizes", "weights_nan", "weights_bytes", "sha", "policy_shape",
                                 "policy_nan", "policy_hidden", "norm", "indices", "losses", "version"]))  # fmt: skip
    if what == "arch":
        m.architecture_json = draw(st.sampled_from(["null", "[1]", "{", '{"kind": "gail"}', "{}", '"x"']))
    elif what == "dims":
        arch[draw(st.sampled_from(["obs_dim", "act_dim"]))] = draw(st.sampled_from([0, 3, 17, -1, 2**40, "4", None]))
        m.architecture_json = json.dumps(arch)
    elif what == "sizes":  # sizes that would allocate before anything else could object
        arch[draw(st.sampled_from(["hidden", "state_head"]))] = draw(st.sampled_from([10**9, -5, 2.5, True, "64"]))
        m.architecture_json = json.dumps(arch)
    elif what in ("weights_nan", "policy_nan"):
        field = "weights" if what == "weights_nan" else "policy_weights"
        tensors = {k: v.copy() for k, v in load(bytes(getattr(m, field))).items()}
        key = draw(st.sampled_from(sorted(tensors)))
        tensors[key].reshape(-1)[0] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        data, digest = _tensors_msg_bytes(tensors)
        setattr(m, field, data)
        setattr(m, "weights_sha256" if field == "weights" else "policy_sha256", digest)
    elif what == "weights_bytes":  # not safetensors, with a checksum that matches them
        m.weights = draw(st.binary(max_size=64))
        m.weights_sha256 = hashlib.sha256(bytes(m.weights)).hexdigest()
    elif what == "sha":
        m.weights_sha256 = "0" * 64
    elif what == "policy_shape":
        from lfl_nodes.core.ppo import GaussianActor

        actor = GaussianActor(draw(st.sampled_from([3, 5])), draw(st.sampled_from([1, 2])), 64)
        m.policy_weights, m.policy_sha256 = _tensors_msg_bytes({k: v.numpy() for k, v in actor.state_dict().items()})
    elif what == "policy_hidden":
        p = json.loads(m.policy_architecture_json)
        p["hidden"] = draw(st.sampled_from([10**9, 0, "64", 32]))
        m.policy_architecture_json = json.dumps(p)
    elif what == "norm":
        m.obs_mean = draw(st.sampled_from([[0.0] * 3, [float("nan")] * 4, [0.0] * 17]))
    elif what == "indices":
        m.policy_indices = []
    elif what == "losses":
        m.loss_names = [*m.loss_names, "extra"]
    else:
        m.version = 0
    return m


def test_the_observer_policy_refuses_every_mutated_reward_model(graph):
    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode

    base = _valid_reward_model()
    node = graph.add(ObserverPolicyNode(context=graph.context, parameter_overrides=overrides(
        env_id="InvertedPendulum-v5", num_envs=2, num_steps=64, num_minibatches=2, num_updates=1)))  # fmt: skip

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
    @given(m=mutated_models(base))
    def check(m):
        before = node.refused
        node.on_model(m)  # called directly: the subscription's callback, without DDS timing
        assert node.refused == before + 1 and node.proc is None and node.version == 0

    check()
