"""Observing a learner this project did not write: the publishing API and the SB3 callback."""

import numpy as np
import pytest

from lfl_nodes.core.trajectory import TrajectoryError
from lfl_nodes.nodes.common import overrides
from lfl_nodes.nodes.observer import ObserverNode
from lfl_nodes.nodes.publish import TrajectoryPublisher

ENV = "InvertedPendulum-v5"  # obs 4, act 1


def observer(graph, tmp_path, **kw):
    return graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=0, **kw)))  # fmt: skip


def test_any_python_learner_publishes_its_policies_with_the_api(graph, tmp_path):
    import rclpy

    obs = observer(graph, tmp_path)
    node = graph.add(rclpy.create_node("my_learner", context=graph.context))
    pub = TrajectoryPublisher(node, chunk_steps=100)
    assert pub.wait_for_subscribers(1, timeout_s=20)
    rng = np.random.default_rng(0)
    for k in range(3):
        s = rng.standard_normal((250, 4)).astype(np.float32)
        s2 = np.roll(s, -1, 0)
        done = np.zeros(250, bool)
        assert pub.publish(k, s, s2, rng.standard_normal(250), done, done) == 3  # 250 steps in 100-step chunks
    graph.wait_for(lambda: obs.buffer.complete_policies() == [0, 1, 2], 20, "three policies")
    assert obs.buffer.run_id == pub.run_id and pub.run_id.startswith("my_learner-")
    sent = pub.published_chunks
    bad = rng.standard_normal((10, 4))
    bad[3, 1] = np.nan
    with pytest.raises(TrajectoryError, match="NaN"):  # refused before anything is sent
        pub.publish(3, bad, bad, np.zeros((10, 1)), np.zeros(10, bool), np.zeros(10, bool))
    assert pub.published_chunks == sent


def test_the_api_sends_the_learner_nodes_chunks_for_the_same_steps(graph):
    """The project's learner node publishes through TrajectoryPublisher: the same steps given to
    the API by hand (the same run id and chunk size) give the same messages, field for field (the
    normalisation statistics among them, as float64: not rounded to float32)."""
    import rclpy

    from lfl_msgs.msg import TrajectoryChunk
    from lfl_nodes.core.trajectory import Trajectory
    from lfl_nodes.nodes.common import TRAJECTORY_QOS, TRAJECTORY_TOPIC
    from lfl_nodes.nodes.conversions import chunk_to_trajectory
    from lfl_nodes.nodes.learner import LearnerNode

    got = []
    sub_node = graph.add(rclpy.create_node("chunk_sink", context=graph.context))
    sub_node.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, got.append, TRAJECTORY_QOS)
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, num_envs=2, num_steps=150, num_minibatches=2, num_updates=2, chunk_steps=64)))  # fmt: skip
    graph.wait_for(lambda: learner.done, 240, "learner")
    graph.wait_for(lambda: len(got) == 6, 30, "2 policies x 3 chunks")
    by_policy, stats = {}, {}
    for m in got:
        by_policy.setdefault(m.policy_index, []).append(chunk_to_trajectory(m))
        stats[m.policy_index] = (np.asarray(m.obs_mean), np.asarray(m.obs_var), m.obs_count)  # as sent (float64)
    again = []
    pub = TrajectoryPublisher(learner, got[0].run_id, chunk_steps=64)
    pub.pub.publish = again.append  # what the API would send, kept instead
    for k, pieces in sorted(by_policy.items()):
        t = Trajectory.concatenate(pieces)
        pub.publish(k, t.observations, t.next_observations, t.actions, t.terminated, t.truncated, t.env_index,
                    *stats[k], block=False)  # fmt: skip
    fields = [f for f in TrajectoryChunk.get_fields_and_field_types() if f != "header"]
    assert len(again) == len(got)
    for a, b in zip(again, got, strict=True):
        for f in fields:
            assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))), f


def test_an_sb3_learner_is_observed_through_its_callback(graph, tmp_path):
    import gymnasium as gym
    import rclpy
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    from lfl_nodes.nodes.sb3 import LfLCallback

    obs = observer(graph, tmp_path)
    node = graph.add(rclpy.create_node("sb3_learner", context=graph.context))
    pub = TrajectoryPublisher(node)
    assert pub.wait_for_subscribers(1, timeout_s=20)
    ends_seen = {0: [], 1: []}  # each env's raw terminal observations, under VecNormalize

    class KeepEnds(gym.Wrapper):
        def step(self, action):
            o, r, term, trunc, info = self.env.step(action)
            if term or trunc:
                ends_seen[self.index].append(np.asarray(o, np.float32))
            return o, r, term, trunc, info

    made = []

    def keep_ends(e):  # DummyVecEnv makes env 0, then env 1
        made.append(KeepEnds(e))
        made[-1].index = len(made) - 1
        return made[-1]

    env = VecNormalize(make_vec_env(ENV, n_envs=2, seed=0, wrapper_class=keep_ends))
    model = PPO("MlpPolicy", env, n_steps=200, batch_size=100, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=3 * 2 * 200, callback=LfLCallback(pub, envs=[0, 1]))
    graph.wait_for(lambda: len(obs.buffer.complete) == 6, 30, "3 policies x 2 envs")
    assert obs.buffer.complete_policies() == [0, 1, 2]
    t = obs.buffer.complete[(1, 1)]
    assert t.num_steps == 200 and t.obs_mean.shape == (4,) and t.obs_count > 0  # VecNormalize's statistics
    ends = t.terminated | t.truncated
    # Raw observations, and s' is the next row's s except where an episode ended (the terminal s').
    assert np.allclose(t.next_observations[:-1][~ends[:-1]], t.observations[1:][~ends[:-1]], atol=1e-5)
    assert ends.any() and np.abs(t.observations).max() < 10 and t.terminated.any()
    # SB3's own record of its last rollout (policy 2); its training pass flattened these env-major
    buf = {k: getattr(model.rollout_buffer, k).reshape(2, 200, -1) for k in ("actions", "observations")}
    starts = model.rollout_buffer.episode_starts  # (steps, envs): step t starts an episode if t - 1 ended one
    last = [obs.buffer.complete[(2, e)] for e in (0, 1)]
    for e in (0, 1):
        assert np.array_equal(last[e].actions, buf["actions"][e])  # the sampled actions, before the env's clip
        assert np.array_equal(starts[1:, e].astype(bool), (last[e].terminated | last[e].truncated)[:-1])
    # SB3 keeps each observation normalised with the statistics of its step (VecNormalize adds every
    # new observation first); ours are raw, with the statistics the rollout started from.
    rms = RunningMeanStd(shape=(4,))
    rms.mean, rms.var, rms.count = last[0].obs_mean.copy(), last[0].obs_var.copy(), last[0].obs_count
    for t in range(200):
        raw = np.stack([last[0].observations[t], last[1].observations[t]])
        if t:
            rms.update(raw)
        want = np.clip((raw - rms.mean) / np.sqrt(rms.var + env.epsilon), -env.clip_obs, env.clip_obs)
        assert np.allclose(want, buf["observations"][:, t], atol=1e-5), t
    # s' at each episode end is the raw terminal observation, un-normalised from VecNormalize's
    # normalised copy: the same to float rounding where no entry reached clip_obs.
    for e in (0, 1):
        published = [t.next_observations[t.terminated | t.truncated] for k, ee in sorted(obs.buffer.complete)
                     if ee == e for t in [obs.buffer.complete[(k, e)]]]  # fmt: skip
        got = np.concatenate(published)
        assert len(got) == len(ends_seen[e]) > 0
        assert np.allclose(got, np.stack(ends_seen[e]), rtol=1e-4, atol=1e-4), e
    with pytest.raises(TypeError, match="on-policy"):
        SAC("MlpPolicy", gym.make(ENV), seed=0, device="cpu").learn(10, callback=LfLCallback(pub))


def test_an_a2c_learner_publishes_sb3s_own_steps_and_terminal_observations(graph, tmp_path):
    """A2C, no VecNormalize, env 1 of 2 chosen: every published row is what SB3 handed its callbacks
    at that step, exactly, and s' at an episode end is SB3's ``terminal_observation`` (not the reset one)."""
    import rclpy
    from stable_baselines3 import A2C
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.env_util import make_vec_env

    from lfl_nodes.nodes.sb3 import LfLCallback

    class Record(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows = []  # across both learn calls

        def _on_step(self) -> bool:
            loc = self.locals
            ends = [
                info.get("terminal_observation") if d else None
                for d, info in zip(loc["dones"], loc["infos"], strict=True)
            ]
            truncated = [bool(info.get("TimeLimit.truncated", False)) for info in loc["infos"]]
            self.rows.append((loc["obs_tensor"].cpu().numpy().copy(), loc["new_obs"].copy(), loc["actions"].copy(),
                              loc["dones"].copy(), ends, truncated))  # fmt: skip
            return True

    obs = observer(graph, tmp_path)
    pub = TrajectoryPublisher(graph.add(rclpy.create_node("a2c_learner", context=graph.context)))
    assert pub.wait_for_subscribers(1, timeout_s=20)
    record = Record()
    model = A2C("MlpPolicy", make_vec_env(ENV, n_envs=2, seed=1), n_steps=100, seed=1, device="cpu")
    model.learn(total_timesteps=3 * 2 * 100, callback=CallbackList([LfLCallback(pub, envs=[1]), record]))
    # A learn that continues the model continues the policy count (SB3's updates, not this callback's).
    model.learn(total_timesteps=2 * 100, callback=CallbackList([LfLCallback(pub, envs=[1]), record]),
                reset_num_timesteps=False)  # fmt: skip
    graph.wait_for(lambda: len(obs.buffer.complete) == 4, 30, "4 policies of env 1")
    assert sorted(obs.buffer.complete) == [(k, 1) for k in range(4)]  # env 1 alone, as asked
    n_ends = 0
    for k in range(4):
        rows = record.rows[100 * k : 100 * (k + 1)]
        for e in (1,):
            t = obs.buffer.complete[(k, e)]
            assert t.policy_index == k and t.env_index == e and t.num_steps == 100
            for i, (o, new, a, done, ends, trunc) in enumerate(rows):
                assert np.array_equal(t.observations[i], o[e].astype(np.float32))
                assert np.array_equal(t.actions[i], a[e].astype(np.float32))
                want_next = ends[e] if done[e] else new[e]
                assert np.array_equal(t.next_observations[i], np.asarray(want_next, np.float32)), (k, e, i)
                assert (t.terminated[i], t.truncated[i]) == (bool(done[e]) and not trunc[e], bool(done[e]) and trunc[e])
                n_ends += bool(done[e])
    assert n_ends >= 4  # InvertedPendulum falls often under an untrained policy: the ends were exercised


def _steps(n: int = 5):
    s = np.zeros((n, 4), np.float32)
    return s, s.copy(), np.zeros((n, 1), np.float32), np.zeros(n, bool), np.zeros(n, bool)


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("obs_count", np.nan, "obs_count: must be finite and >= 0"),
        ("obs_count", -1.0, "obs_count: must be finite and >= 0"),
        ("policy_index", -1, "policy_index: must be an integer in"),
        ("env_index", 2**32, "env_index: must be an integer in"),  # over TrajectoryChunk's uint32
        ("num_actions", 1.0, "num_actions: must be an integer in"),
    ],
)
def test_a_trajectory_with_a_bad_count_or_index_is_refused_naming_the_field(field, value, problem):
    from dataclasses import replace

    from lfl_nodes.core.trajectory import Trajectory

    good = Trajectory(*_steps(), obs_mean=np.zeros(4), obs_var=np.ones(4), obs_count=10.0).validate()
    with pytest.raises(TrajectoryError, match=problem) as e:
        replace(good, **{field: value}).validate()
    assert e.value.field == field


def test_the_api_refuses_a_bad_count_or_index_with_a_trajectory_error_before_sending(graph):
    import rclpy

    pub = TrajectoryPublisher(graph.add(rclpy.create_node("bad_learner", context=graph.context)))
    sent = []
    pub.pub.publish = sent.append
    for policy_index, kw, problem in [
        (0, {"obs_mean": np.zeros(4), "obs_var": np.ones(4), "obs_count": np.nan}, "obs_count"),
        (-1, {}, "policy_index"),  # rosidl would raise AssertionError while filling the message
        (0, {"env_index": 2**32}, "env_index"),
    ]:
        with pytest.raises(TrajectoryError, match=problem):
            pub.publish(policy_index, *_steps(), **kw)
    assert sent == [] and pub.published_chunks == 0


def test_the_learner_node_stops_on_a_diverged_policy_and_sends_none_of_it(graph, capfd):
    """A policy whose steps fail validate() (NaN actions: a diverged PPO) stops the run as a
    failed learner does (exit code 1), with an error naming the policy; none of its envs is sent."""
    from types import SimpleNamespace

    from lfl_nodes.core.trajectory import Trajectory
    from lfl_nodes.nodes.learner import LearnerNode

    # So many subscribers awaited that it never starts its own learner: the test hands it a policy.
    learner = graph.add(LearnerNode(context=graph.context, parameter_overrides=overrides(
        env_id="gridworld", wait_for_subscribers=1000)))  # fmt: skip
    sent = []
    learner.publisher.pub.publish = sent.append
    good = Trajectory(*_steps())
    bad = Trajectory(*_steps(), env_index=1)
    bad.actions[2, 0] = np.nan
    learner.backend.outcome = lambda step: ([good, bad], (0.0, 0.0, 0, np.nan), 10)
    learner._publish(SimpleNamespace(policy_index=7))
    assert sent == [] and learner.published == 0 and learner.invalid_trajectories == 1
    assert learner.exit_code == 1 and learner.done and learner.timer.is_canceled()
    graph.wait_for(lambda: "policy 7 produced an invalid trajectory (actions: contains NaN" in capfd.readouterr().err,
                   5, "the error in the log")  # fmt: skip
