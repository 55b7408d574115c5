"""learner node: a learner that improves its policy and publishes, per policy update, the steps
that policy produced (TrajectoryChunk, no rewards) and its true score (LearnerProgress).

``env_id:=gridworld`` runs one of the four grid-world learners (``learner:=spi|svi|qlearning|random``);
a Gymnasium MuJoCo id (``HalfCheetah-v5`` ...) runs the core PPO (all PPOConfig fields are
parameters; ``backend:=sb3``: Stable-Baselines3's PPO) and publishes the recorded env's steps of
each policy. The learner runs in a worker thread (grid world) or a child process (PPO); the
executor only publishes what it hands over.
"""

from __future__ import annotations

import math
import multiprocessing
import queue
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Header

from lfl_msgs.msg import LearnerProgress
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.evaluation import grid_score
from lfl_nodes.core.gridworld import make_gridworld
from lfl_nodes.core.gridworld_learners import GridLearnerConfig, run_learner
from lfl_nodes.core.metrics import MetricsLog, eta_s
from lfl_nodes.core.policy import evaluate_both
from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.core.trajectory import TrajectoryError
from lfl_nodes.core.vector_env import check_env_id
from lfl_nodes.nodes.common import (
    LEARNER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    declare_config,
    help_requested,
    spin_node,
)
from lfl_nodes.nodes.publish import TrajectoryPublisher


@dataclass
class LearnerNodeConfig:
    env_id: str = "gridworld"  # gridworld, or a Gymnasium id for the PPO learner (HalfCheetah-v5, ...)
    chunk_steps: int = 2048  # steps per TrajectoryChunk message
    period_s: float = 0.0  # pause between published policies (0 = as fast as the learner goes)
    wait_for_subscribers: int = 1  # start once this many trajectory subscribers matched
    wait_for_progress_subscribers: int = 0  # ... and this many LearnerProgress subscribers
    exit_when_done: bool = True  # stop the node once every policy is published
    publish_from: int = 0  # MuJoCo: publish policies from this index on (the paper observes 30..40)
    publish_every: int = 1  # MuJoCo: ... and every N-th after it (Hopper, Ant: 10..30 every 5)
    eval_episodes: int = 0  # MuJoCo: score each published policy on this many fixed-seed episodes
    eval_seed: int = 10_000  # (0 episodes: LearnerProgress carries the training episodes' returns)
    metrics_dir: str = ""  # DIR/learner_<run id>.csv: a row per PPO update (losses, timings) or grid policy ("" = off)
    # MuJoCo: lfl (this project's PPO, the PPOConfig parameters) or sb3 (Stable-Baselines3's PPO with
    # SB3's own defaults on one env; of PPOConfig only env_id, num_updates and seed apply)
    backend: str = "lfl"

    def __post_init__(self):
        if self.chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {self.chunk_steps}")
        if self.publish_every < 1:
            raise ValueError(f"publish_every must be >= 1, got {self.publish_every}")
        if self.backend not in ("lfl", "sb3"):
            raise ValueError(f"backend must be lfl or sb3, got {self.backend!r}")
        if self.publish_from < 0 or self.eval_episodes < 0 or self.period_s < 0:
            raise ValueError("publish_from, eval_episodes and period_s must be >= 0")
        check_range(self, "period_s wait_for_subscribers wait_for_progress_subscribers eval_seed", 0)
        check_env_id(self.env_id)


class GridBackend:
    """The grid-world learners (``learner:=spi|svi|qlearning|random``) in a thread of this process:
    numpy only and fast, so no process of their own."""

    tick_s = 0.01

    def __init__(self, node: LearnerNode):
        self.cfg = declare_config(node, GridLearnerConfig)
        self.world = make_gridworld()
        self.total, self.name = self.cfg.k() + 1, self.cfg.learner  # k() refuses an unknown learner
        self.steps: queue.Queue = queue.Queue(maxsize=4)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._learn, name="learner", daemon=True)
        self.env_steps = 0

    def start(self) -> None:
        self.thread.start()

    def _learn(self) -> None:
        try:
            for step in run_learner(self.world, self.cfg):
                while not self.stop.is_set():
                    try:
                        self.steps.put(step, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self.stop.is_set():
                    return
        except Exception as e:  # reported on the executor thread
            self.steps.put(e)
        self.steps.put(None)

    def outcome(self, step) -> tuple[list, tuple[float, float, int, float], int]:
        """(trajectories to publish, (score, std, episodes, mean-action score), env steps so far) of a
        policy: the soft score J (no mean action in the grid world)."""
        self.env_steps += step.trajectory.num_steps
        return [step.trajectory], (grid_score(self.world, step.policy), 0.0, 0, math.nan), self.env_steps

    def eta(self, policy_index: int, elapsed: float) -> float:
        return 0.0

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=5)


class PPOBackend:
    """PPO on a Gymnasium env, ours (``backend:=lfl``, every PPOConfig field a parameter) or
    Stable-Baselines3's (``backend:=sb3``), in a spawned child process: in a thread of this process
    it ran at half speed (docs/results/ros_overhead.md). The queue only links the node to its child."""

    tick_s = 0.05  # a policy every few seconds

    def __init__(self, node: LearnerNode):
        self.cfg, n = declare_config(node, PPOConfig), node.cfg
        self.total = len(range(n.publish_from, self.cfg.num_updates, n.publish_every))
        self.name = "ppo" if n.backend == "lfl" else "sb3"
        self.eval_episodes = n.eval_episodes
        if n.backend == "sb3":
            from lfl_nodes.nodes.sb3 import sb3_worker as worker  # SB3 imported only when asked for
        else:
            worker = ppo_worker
        ctx = multiprocessing.get_context("spawn")
        self.steps = ctx.Queue(maxsize=4)
        args = (self.cfg, n.publish_from, n.eval_episodes, n.eval_seed, self.steps, n.publish_every)
        self.proc = ctx.Process(target=worker, name=f"{self.name}_learner", daemon=True, args=args)

    def start(self) -> None:
        self.proc.start()

    def outcome(self, step) -> tuple[list, tuple[float, float, int, float], int]:
        """Fixed-seed evaluation episodes (sampled and mean action), or without them the true returns
        of the training episodes this policy finished (evaluation only; no mean-action score)."""
        if step.evaluation is not None:
            s = step.evaluation
            return step.trajectories, (s.sampled, s.sampled_std, self.eval_episodes, s.mean_action), step.env_steps
        r = np.asarray(step.episode_returns)
        score = (float(r.mean()), float(r.std()), len(r), math.nan) if len(r) else (math.nan, 0.0, 0, math.nan)
        return step.trajectories, score, step.env_steps

    def eta(self, policy_index: int, elapsed: float) -> float:
        """Seconds left of the run, at the mean pace of its updates so far."""
        return eta_s(policy_index + 1, self.cfg.num_updates, elapsed)

    def close(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5)  # close + destroy_node (10 s) stay well inside spin_node's grace


class LearnerNode(Node):
    """Publishes what its backend (GridBackend, PPOBackend) learns: each policy's steps through
    the TrajectoryPublisher any learner can use, and its true score on LearnerProgress."""

    def __init__(self, **node_kwargs):
        super().__init__("learner", **node_kwargs)
        self.cfg = declare_config(self, LearnerNodeConfig)
        self.backend = None
        if help_requested():  # --help: the parameters only (no run, no child process, no publisher)
            declare_config(self, GridLearnerConfig if self.cfg.env_id == "gridworld" else PPOConfig)
            self.done = True
            return
        self.backend = GridBackend(self) if self.cfg.env_id == "gridworld" else PPOBackend(self)
        self.learner_cfg, self.total = self.backend.cfg, self.backend.total
        self.run_id = f"{self.cfg.env_id}-{self.backend.name}-{uuid.uuid4().hex[:8]}"
        self.publisher = TrajectoryPublisher(self, self.run_id, self.cfg.chunk_steps)  # the API any learner uses
        self.pub = self.publisher.pub
        self.progress = self.create_publisher(LearnerProgress, LEARNER_PROGRESS_TOPIC, PROGRESS_QOS)
        self.started = False
        self.done = False
        self.exit_code = 0
        self.published = 0
        self.invalid_trajectories = 0  # policies refused by validate(): the run stops at the first
        self.t0 = time.monotonic()
        self.last_publish = 0.0
        self.timer = self.create_timer(self.backend.tick_s, self._tick)
        self.metrics = MetricsLog(Path(self.cfg.metrics_dir) / f"learner_{self.run_id}.csv" if self.cfg.metrics_dir
                                  else None)  # fmt: skip
        self.get_logger().info(f"run {self.run_id}: {self.learner_cfg}")

    def _tick(self) -> None:
        if not self.started:
            if (
                self.pub.get_subscription_count() < self.cfg.wait_for_subscribers
                or self.progress.get_subscription_count() < self.cfg.wait_for_progress_subscribers
            ):
                return  # discovery, no fixed sleep
            self.started = True
            self.t0 = time.monotonic()
            self.backend.start()
        if time.monotonic() - self.last_publish < self.cfg.period_s:
            return
        try:
            item = self.backend.steps.get_nowait()
        except queue.Empty:
            return
        if isinstance(item, UpdateProgress):
            self.metrics.write(policy=item.policy_index, env_steps=item.env_steps, published=0,
                               train_return=item.train_return, steps_per_second=item.steps_per_second,
                               score=math.nan, mean_action_score=math.nan, loss=item.losses,
                               seconds=item.timings)  # fmt: skip
            self.get_logger().info(
                f"update {item.policy_index + 1}/{self.learner_cfg.num_updates} (policy {item.policy_index}, not "
                f"observed): train return {item.train_return:.1f}, {item.steps_per_second:.0f} steps/s, "
                f"ETA {self._eta(item.policy_index):.0f} s"
            )
            return
        if item is None or isinstance(item, Exception):
            if isinstance(item, Exception):
                self.get_logger().error(f"learner failed: {item}")
                self.exit_code = 1
            self._finish()
            return
        self._publish(item)

    def _publish(self, step) -> None:
        stamp = self.get_clock().now().to_msg()
        trajs, (score, std, episodes, mean_action), env_steps = self.backend.outcome(step)
        try:  # all of this policy's envs before any is sent: none of a bad policy goes out
            for traj in trajs:
                traj.validate()
        except TrajectoryError as e:  # e.g. NaN actions from a diverged policy: the run cannot go on
            self.invalid_trajectories += 1
            self.get_logger().error(f"learner failed: policy {step.policy_index} produced an invalid trajectory "
                                    f"({e}); stopping")  # fmt: skip
            self.exit_code = 1
            self.backend.close()  # its later policies would never be read
            self._finish()
            return
        for traj in trajs:  # MuJoCo: every env of PPOConfig.publish_envs
            self.publisher.publish_trajectory(traj, block=False)  # acks are awaited in _finish
        rate = env_steps / max(time.monotonic() - self.t0, 1e-9)
        self.progress.publish(LearnerProgress(
            header=Header(stamp=stamp), run_id=self.run_id, env_id=self.cfg.env_id, policy_index=step.policy_index,
            env_steps=env_steps, return_mean=score, return_std=std, num_episodes=episodes, steps_per_second=rate,
            mean_action_return_mean=mean_action,
        ))  # fmt: skip
        self.published += 1
        self.last_publish = time.monotonic()
        if isinstance(self.backend, PPOBackend):
            r = step.episode_returns
            self.metrics.write(policy=step.policy_index, env_steps=env_steps, published=1,
                               train_return=float(np.mean(r)) if r else math.nan, steps_per_second=rate,
                               score=score, mean_action_score=mean_action, loss=step.losses,
                               seconds=step.timings)  # fmt: skip
        else:  # the grid world: a policy's soft score is all it has
            self.metrics.write(policy=step.policy_index, env_steps=env_steps, published=1, steps_per_second=rate,
                               score=score)  # fmt: skip
        ma = "" if math.isnan(mean_action) else f" (mean action {mean_action:.3f})"
        self.get_logger().info(
            f"policy {step.policy_index} ({self.published}/{self.total}): score {score:.3f}{ma}, "
            f"{sum(t.num_steps for t in trajs)} steps published "
            f"({rate:.0f} steps/s, ETA {self._eta(step.policy_index):.1f} s)"
        )

    def _eta(self, policy_index: int) -> float:
        return self.backend.eta(policy_index, time.monotonic() - self.t0)

    def _finish(self) -> None:
        self.timer.cancel()
        for pub, what in ((self.pub, "trajectory chunk"), (self.progress, "progress message")):
            if not pub.wait_for_all_acked(Duration(seconds=30)):
                self.get_logger().warning(f"not every {what} was acknowledged before exit")
        self.get_logger().info(f"done: {self.published} policies published")
        if self.cfg.exit_when_done:
            self.done = True

    def close(self) -> None:
        if self.backend is None:  # --help
            return
        self.metrics.close()
        self.backend.close()


@dataclass
class UpdateProgress:
    """An update that is not published: logged (picklable, plain values)."""

    policy_index: int
    env_steps: int
    steps_per_second: float
    train_return: float
    losses: dict[str, float]
    timings: dict[str, float]


def ppo_worker(cfg: PPOConfig, publish_from: int, eval_episodes: int, eval_seed: int, out, publish_every: int = 1
               ) -> None:  # fmt: skip
    """The PPO learner in a child process: each published update (with its evaluation) goes to
    ``out``; None marks the end, an exception a failure."""
    try:
        for step in train(cfg):
            if step.policy_index < publish_from or (step.policy_index - publish_from) % publish_every:
                r = step.episode_returns
                out.put(UpdateProgress(step.policy_index, step.env_steps, step.steps_per_second,
                                       float(np.mean(r)) if r else math.nan, step.losses, step.timings))  # fmt: skip
                continue
            p, step.evaluation = step.policy, None
            if eval_episodes > 0:  # both modes: a narrower std alone wins sampled returns
                step.evaluation = evaluate_both(p.actor, p.norm, cfg.env_id, eval_episodes, eval_seed, cfg.hidden,
                                                cfg.clip_obs)  # fmt: skip
            # Torch tensors would travel as shared-memory handles that die with this process
            # (FileNotFoundError in the parent): send numpy and plain values only.
            step.policy = step.after = None
            out.put(step)
    except Exception as e:
        out.put(RuntimeError(f"{type(e).__name__}: {e}"))
    out.put(None)


def main(args=None):
    raise SystemExit(spin_node(LearnerNode, args))
