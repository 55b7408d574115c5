"""Fuzzing the door: random TrajectoryChunk messages (sizes, dims, strings, NaN/Inf, discrete
ranges) never crash the conversion, the buffer or a live observer; each is accepted or counted
as rejected by reason, and valid chunks are accepted exactly once. Mutated RewardModel messages
never crash the observer policy: each is refused and counted (over DDS, by the reason it must
give, read on its status service), nothing starts training on it, and a valid one is taken once.

Each live example runs its nodes in a namespace of its own, so that no earlier example's node
hears it."""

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


def valid_grid_policy(k: int, run="run-a", steps=10) -> list[TrajectoryChunk]:
    """A grid-world policy's trajectory (state and action indices) in chunks of 4 steps."""
    from lfl_nodes.core.gridworld import make_gridworld

    w, rng = make_gridworld(), np.random.default_rng(k)
    idx = lambda n: rng.integers(0, n, (steps, 1)).astype(np.float32)  # noqa: E731
    no = np.zeros(steps, bool)
    t = Trajectory(idx(w.num_states), idx(w.num_states), idx(w.num_actions), no, no, policy_index=k,
                   num_states=w.num_states, num_actions=w.num_actions)  # fmt: skip
    return trajectory_to_chunks(t, run, max_steps=4)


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
@given(junk=st.lists(chunks(), min_size=10, max_size=20), cut=st.integers(0, 20))
def test_a_live_observer_takes_random_chunks_without_a_crash(graph, tmp_path, junk, cut):
    """Junk around two valid grid-world policies, in order, over DDS: every message accepted or
    counted by reason, and the valid chunks, only they, accepted and stored, each exactly once. (No
    junk chunk can be valid here: none has the grid world's 25 states and 4 actions.)"""
    import rclpy

    from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC, overrides
    from lfl_nodes.nodes.observer import ObserverNode

    n = len(graph.nodes)
    out = tmp_path / f"obs{n}"
    obs = graph.add(ObserverNode(context=graph.context, namespace=f"/fuzz{n}", parameter_overrides=overrides(
        env_id="gridworld", output_dir=str(out), fit_every=0)))  # fmt: skip
    node = graph.add(rclpy.create_node("fuzz_pub", namespace=f"/fuzz{n}", context=graph.context))
    pub = node.create_publisher(TrajectoryChunk, TRAJECTORY_TOPIC, TRAJECTORY_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() >= 1, 10, "discovery")
    good = [m for k in (7, 8) for m in valid_grid_policy(k)]
    stream = junk[:cut] + good + junk[cut:]
    for m in stream:
        pub.publish(m)
    b = obs.buffer
    graph.wait_for(lambda: b.accepted_chunks + sum(b.rejected.values()) >= len(stream), 30,
                   "every message accounted for")  # fmt: skip
    assert b.accepted_chunks + sum(b.rejected.values()) == len(stream)
    assert b.accepted_chunks == len(good) and b.complete_policies() == [7, 8] and b.run_id == "run-a"
    stored = sorted((out / "chunks").rglob("*.safetensors"))
    assert len(stored) == len(good) and all(p.parent.name == "run-a" for p in stored)  # only accepted ones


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
    what = draw(st.sampled_from(["arch", "dims", "sizes", "numbers", "weights_nan", "weights_bytes", "sha",
                                 "policy_shape", "policy_nan", "policy_hidden", "norm", "indices", "losses",
                                 "version"]))  # fmt: skip
    if what == "arch":  # "[" * 100000: json.loads raises RecursionError, not a JSONDecodeError
        m.architecture_json = draw(st.sampled_from(["null", "[1]", "{", '{"kind": "gail"}', "{}", '"x"', "[" * 100000,
                                                    " " * (2**20 + 1)]))  # fmt: skip
    elif what == "numbers":  # JSON admits NaN and Infinity; a string or a non-positive clip is no number here
        key = draw(st.sampled_from(["reward_offset", "reward_scale", "absorbing_reward", "clip_obs"]))
        bad = [float("nan"), float("inf"), "1", None, True] + [0, -1.0, "<absent>"] * (key == "clip_obs")
        arch[key] = draw(st.sampled_from(bad))
        if arch[key] == "<absent>":  # the one with no default
            del arch[key]
        m.architecture_json = json.dumps(arch)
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
        m.obs_mean, m.obs_var = draw(
            st.sampled_from(
                [
                    ([0.0] * 3, m.obs_var),
                    ([float("nan")] * 4, m.obs_var),
                    ([0.0] * 17, m.obs_var),
                    (m.obs_mean, [1.0, 1.0, -1e-3, 1.0]),
                ]
            )
        )
    elif what == "indices":
        m.policy_indices = draw(st.sampled_from([[], [3], [1, 0], [2, 2]]))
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


TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40)
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)


def _copy_model(m):
    from lfl_msgs.msg import RewardModel

    out = RewardModel()
    for f in m.get_fields_and_field_types():
        setattr(out, f, getattr(m, f))
    return out


def _arch_reason(text: str) -> str:
    """What observer_policy must say to an architecture_json of ``text`` (the rest valid)."""
    import json

    try:
        arch = json.loads(text)
    except ValueError:
        return "malformed"
    if not isinstance(arch, dict):
        return "malformed"
    return "wrong_env"  # a dict that is not the grid's own: drawn so that it never is


@st.composite
def grid_models(draw, base):
    """(reason, message): the valid grid-world model ``base`` of run "run" with one field drawn at
    random, and the reason an observer_policy following run "run" at v0 must refuse it with."""
    import json

    from lfl_nodes.core.checkpoint import encode_tensors, sha256

    m = _copy_model(base)
    m.version = draw(st.integers(1, 50))
    arch = json.loads(m.architecture_json)
    S, A = arch["num_states"], arch["num_actions"]
    what = draw(st.sampled_from(["run", "version", "sha", "policy_sha", "payload", "arch_json", "dims", "kind",
                                 "shape", "not_finite", "norm", "indices", "losses"]))  # fmt: skip
    if what == "run":
        m.run_id = draw(TEXT.filter(lambda r: r != "run"))
        return "foreign_run", m
    if what == "version":
        m.version = 0
        return "not_newer", m
    if what in ("sha", "policy_sha"):
        field = "weights_sha256" if what == "sha" else "policy_sha256"
        setattr(m, field, draw(st.one_of(TEXT, st.just("0" * 64)).filter(lambda h: h != getattr(base, field))))
        return "checksum", m
    if what == "payload":  # bytes that are no safetensors (or none), with the checksum they have
        m.weights = draw(st.binary(max_size=64))
        m.weights_sha256 = sha256(bytes(m.weights))
        return "malformed", m
    if what == "arch_json":
        m.architecture_json = draw(st.one_of(TEXT, st.sampled_from(["null", "[1]", "{", '"x"', "3", "{}", "NaN"])))
        return _arch_reason(m.architecture_json), m
    if what in ("dims", "kind"):
        key = draw(st.sampled_from(["num_states", "num_actions"])) if what == "dims" else "kind"
        right = arch[key]
        value = draw(st.one_of(st.integers(-(2**40), 2**40), TEXT, st.none(), st.booleans(), ANY_FLOAT)
                     .filter(lambda v: not (v == right)))  # fmt: skip
        m.architecture_json = json.dumps({**arch, key: value})
        return "wrong_env", m
    if what in ("shape", "not_finite"):
        if what == "shape":
            shape = draw(st.tuples(st.integers(0, 30), st.integers(0, 6)).filter(lambda sh: sh != (S, A)))
            reward = np.zeros(shape)
        else:
            reward = np.zeros((S, A))
            at = draw(st.integers(0, S - 1)), draw(st.integers(0, A - 1))
            reward[at] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        m.weights = encode_tensors({"reward": reward})
        m.weights_sha256 = sha256(bytes(m.weights))
        return ("wrong_env" if what == "shape" else "not_finite"), m
    if what == "norm":  # lengths that differ, or a value that is not finite
        m.obs_mean = draw(st.lists(ANY_FLOAT, max_size=4))
        m.obs_var = draw(st.lists(ANY_FLOAT, max_size=4))
        m.obs_count = draw(ANY_FLOAT)
        values = [*m.obs_mean, *m.obs_var, m.obs_count]
        if len(m.obs_mean) == len(m.obs_var) and all(np.isfinite(values)):
            m.obs_count = float("nan")
        return "malformed", m
    if what == "indices":
        m.policy_indices = []
        return "malformed", m
    m.loss_names = draw(st.lists(TEXT, max_size=3))
    m.loss_values = draw(st.lists(ANY_FLOAT, max_size=3).filter(lambda v: len(v) != len(m.loss_names)))
    return "malformed", m


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))  # a node per example
@given(data=st.data())
def test_a_live_observer_policy_refuses_random_reward_models_over_dds_by_reason(graph, data):
    """Random broken grid-world RewardModels published one by one to a live observer_policy: none
    crashes it, each is refused and counted under the reason it must be (read on its status service),
    and then a valid model is taken, once: sent again it is refused as not newer."""
    from collections import Counter

    import rclpy
    from conftest import grid_reward_model

    from lfl_msgs.msg import RewardModel
    from lfl_msgs.srv import ObserverPolicyStatus
    from lfl_nodes.nodes.common import LATCHED_QOS, POLICY_STATUS_SERVICE, REWARD_MODEL_TOPIC, overrides
    from lfl_nodes.nodes.observer_policy import ObserverPolicyNode

    base = grid_reward_model(version=100, run_id="run")
    sent = data.draw(st.lists(grid_models(base), min_size=6, max_size=12))
    ns = f"/fuzz{len(graph.nodes)}"
    node = graph.add(ObserverPolicyNode(context=graph.context, namespace=ns,
                                        parameter_overrides=overrides(run_id="run")))  # fmt: skip
    pub_node = graph.add(rclpy.create_node("fuzz_pub", namespace=ns, context=graph.context))
    pub = pub_node.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
    graph.wait_for(lambda: pub.get_subscription_count() >= 1, 10, "discovery")
    stream = [*sent, (None, base), ("not_newer", base)]
    for i, (_, m) in enumerate(stream):  # one at a time: the subscription keeps the last one only
        pub.publish(m)
        graph.wait_for(lambda n=i: node.refused + node.accepted_models == n + 1, 20, f"model {i} handled")
    client = pub_node.create_client(ObserverPolicyStatus, POLICY_STATUS_SERVICE)
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(ObserverPolicyStatus.Request())
    graph.wait_for(future.done, 10, "the status answer")
    status = future.result()
    expected = Counter(reason for reason, _ in stream if reason)
    got = dict(zip(status.refused_reasons, status.refused_counts, strict=True))
    assert set(expected) <= set(got) and got == {r: expected[r] for r in got}, [r for r, _ in stream]
    assert status.accepted_models == 1 and status.version == 100 and status.progress_messages == 1
