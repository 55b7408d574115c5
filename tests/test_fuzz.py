"""Fuzzing the door: random TrajectoryChunk messages (sizes, dims, strings, NaN/Inf, discrete
ranges) never crash the conversion, the buffer or a live observer; each is accepted or counted
as rejected by reason, and valid chunks are accepted exactly once."""

import array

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
