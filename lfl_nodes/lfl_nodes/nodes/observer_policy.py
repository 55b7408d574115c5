"""observer_policy node: acts on the recovered reward, switching to each newer RewardModel.

It verifies every model's sha256 and dims before use (a bad one is refused with a log line and
counted by reason, core/observer.py's REFUSE_REASONS, which its status service reports); a model
that fails in any other way while being taken is refused too ("unusable"), and the node keeps its
previous one. It
publishes ObserverProgress scored on the TRUE reward, with the behaviour-cloning baseline (the
cloned last observed policy) beside it.

Grid world: the observer's policy is the soft-optimal policy of the recovered reward under the
true dynamics (alpha = 0.3), as in the paper; it takes milliseconds, so it runs in the callback.
MuJoCo: PPO on the recovered reward (all PPOConfig fields are parameters; 30 updates by default)
from the cloned last observed policy, in a spawned child process (in a thread of this one it ran at
half speed: 4,000 against 7,500 env steps/s in the demo); a newer model goes to the child, which
swaps the reward between two rollouts.
ObserverProgress then carries true-return evaluations on fixed seeds every ``eval_every`` updates.
"""

from __future__ import annotations

import math
import multiprocessing
import queue
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from rclpy.node import Node
from std_msgs.msg import Header

from lfl_msgs.msg import ObserverProgress, RewardModel
from lfl_msgs.srv import ObserverPolicyStatus
from lfl_nodes.core.checkpoint import CheckpointError, ChecksumMismatch, check_writable_dir
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.evaluation import grid_observer_policy, grid_score
from lfl_nodes.core.gridworld import make_gridworld
from lfl_nodes.core.metrics import MetricsLog, eta_s
from lfl_nodes.core.observer import REFUSE_REASONS, ObserverUpdate, Switched, WorkerModel, observer_ppo_worker
from lfl_nodes.core.policy import load_actor
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.reward_model import MAX_WIDTH, REWARD_KINDS
from lfl_nodes.core.vector_env import check_env_id
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    OBSERVER_PROGRESS_TOPIC,
    POLICY_STATUS_SERVICE,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
    declare_config,
    help_requested,
    spin_node,
)
from lfl_nodes.nodes.conversions import msg_to_reward_model

PPO_DEFAULTS = {"num_updates": 30}  # the observer's PPO where it differs from the learner's (paper sec. 6.2)
# |reward| above this is refused: soft value iteration at alpha = 0.3 overflows near 1e308 / alpha
# and never converges; make_gridworld()'s reward and random ones scaled to 1e6 converge in ms (and to 1e306).
MAX_GRID_REWARD = 1e6


@dataclass
class ObserverPolicyConfig:
    env_id: str = "gridworld"  # the environment the observer acts in
    run_id: str = ""  # only use models fitted on this learner run ("" = any)
    wait_for_progress_subscribers: int = 0  # act once this many ObserverProgress subscribers matched
    eval_every: int = 5  # MuJoCo: evaluate the true return every N updates (and after the last)
    eval_episodes: int = 10  # MuJoCo: episodes per evaluation (seeds eval_seed, eval_seed + 1, ...)
    eval_seed: int = 10_000  # the first evaluation episode's seed, the same for every policy scored
    metrics_dir: str = ""  # write DIR/observer_policy.csv: a row per PPO update, per model in the grid world ("" = off)
    exit_when_done: bool = False  # MuJoCo: stop the node after the last update
    # MuJoCo: write DIR/policy.json + its weights (core.policy_file) at each evaluation: the
    # latest scored policy, with its scores ("" = off).
    policy_dir: str = ""

    def __post_init__(self):
        if self.eval_every < 0 or self.eval_episodes < 1 or self.wait_for_progress_subscribers < 0:
            raise ValueError("eval_every and wait_for_progress_subscribers must be >= 0, eval_episodes >= 1")
        check_range(self, "eval_seed", 0)
        check_env_id(self.env_id)
        if self.policy_dir:
            check_writable_dir(self.policy_dir, "policy_dir")  # found here, not by the child's first write


class GridPolicy:
    """Grid world: the soft-optimal policy of each recovered reward under the true dynamics (the
    paper's observer); milliseconds, so in the callback."""

    def __init__(self, node: ObserverPolicyNode):
        self.node, self.world = node, make_gridworld()
        self.policy: np.ndarray | None = None

    def take(self, header, tensors, policy) -> tuple[str, str] | None:
        """Act on a verified model; (reason, why) when it does not fit."""
        S, A = self.world.num_states, self.world.num_actions
        arch = header.architecture
        if arch.get("kind") != "tabular" or (arch.get("num_states"), arch.get("num_actions")) != (S, A):
            return "wrong_env", f"architecture {arch} does not fit the {S}x{A} grid world"
        reward = tensors.get("reward")
        if reward is None or reward.shape != (S, A):
            return "wrong_env", f"reward tensor must have shape {(S, A)}"
        if not np.all(np.isfinite(reward)):
            return "not_finite", "reward tensor that is not finite (NaN or Inf)"
        if np.abs(reward).max() > MAX_GRID_REWARD:
            return "out_of_range", f"reward tensor beyond +-{MAX_GRID_REWARD:g} (max |r| = {np.abs(reward).max():g})"
        # Switched to last: a failure before (the node counts it "unusable") leaves the previous model in use.
        observer = grid_observer_policy(self.world, reward)
        score = grid_score(self.world, observer)
        bc = policy.get("policy")
        bc_ok = bc is not None and bc.shape == (S, A) and np.allclose(bc.sum(axis=1), 1.0)
        bc_score = grid_score(self.world, bc) if bc_ok else math.nan
        n = self.node
        n.metrics.write(reward_model=header.version, policies=len(header.policy_indices), score=score,
                        bc_score=bc_score)  # fmt: skip
        n.publish_progress(header.run_id, header.version, len(header.policy_indices), len(n.history) + 1, 0,
                           (score, 0.0), 0, bc_score, math.nan)  # fmt: skip
        self.policy, n.version = observer, header.version
        n.get_logger().info(
            f"reward model v{header.version} (policies {header.policy_indices[0]}..{header.policy_indices[-1]}): "
            f"observer J = {score:.3f}, behaviour cloning J = {bc_score:.3f}"
        )
        return None

    def drain(self) -> None:
        pass

    def close(self) -> None:
        pass


class PPOPolicy:
    """MuJoCo: PPO on the recovered reward from the cloned policy in a spawned child process; a
    newer model goes to the child, which swaps it in between two rollouts."""

    def __init__(self, node: ObserverPolicyNode):
        self.node = node
        self.ppo_cfg = declare_config(node, PPOConfig, overrides=PPO_DEFAULTS)
        probe = gym.make(node.cfg.env_id)
        self.dims = (probe.observation_space.shape[0], probe.action_space.shape[0])
        probe.close()
        self.proc = None  # the PPO child, started by the first usable model

    def take(self, header, tensors, policy) -> tuple[str, str] | None:
        arch, dims, node = header.architecture, self.dims, self.node
        if arch.get("kind") not in REWARD_KINDS or (arch.get("obs_dim"), arch.get("act_dim")) != dims:
            return "wrong_env", f"architecture {arch} does not fit {node.cfg.env_id} (obs, act) = {dims}"
        model = WorkerModel(header.version, {k: np.asarray(v) for k, v in tensors.items()}, arch,
                            np.asarray(header.obs_mean), np.asarray(header.obs_var), header.obs_count,
                            header.run_id, header.sha256)  # fmt: skip
        try:  # built here only to refuse a bad model (normalisation of other dims too); the child builds its own
            model.reward()
        except (RuntimeError, KeyError, ValueError, TypeError) as e:
            return "wrong_env", f"reward tensors do not load ({type(e).__name__}: {e})"
        if not all(np.isfinite(v).all() for v in (*tensors.values(), *policy.values())):
            return "not_finite", "weights that are not finite (NaN or Inf)"
        if policy:  # checked here, not by a crash of the child that would train from it
            try:
                hidden = header.policy_architecture.get("hidden", 64)
                if not isinstance(hidden, int) or not 1 <= hidden <= MAX_WIDTH:
                    raise ValueError(f"policy hidden must be an int in [1, {MAX_WIDTH}], got {hidden!r}")
                load_actor({k: torch.as_tensor(v) for k, v in policy.items()}, *dims, hidden)
            except (RuntimeError, KeyError, ValueError, TypeError) as e:
                return "wrong_env", f"cloned policy does not load into the env's actor ({type(e).__name__}: {e})"
        if self.proc is not None:
            self.models.put(model)  # the child swaps it in and says so
            node.version, self.num_policies = header.version, len(header.policy_indices)
            return None
        if not policy:
            return "no_policy", "no cloned policy to start from"
        stats = header.norm
        cfg = replace(self.ppo_cfg, env_id=node.cfg.env_id)
        ctx = multiprocessing.get_context("spawn")
        self.updates, self.models, self.stop = ctx.Queue(), ctx.Queue(), ctx.Event()
        args = (cfg, policy, stats, model, node.cfg, self.updates, self.models, self.stop)
        proc = ctx.Process(target=observer_ppo_worker, name="observer_ppo", daemon=True, args=args)
        proc.start()  # kept only once started: a failed start leaves no child to send models to
        self.proc = proc
        node.version, self.num_policies, self.run_id = header.version, len(header.policy_indices), header.run_id
        self.t0 = time.monotonic()  # the ETA is at the pace since (its start and each evaluation included)
        node.get_logger().info(f"training PPO on reward model v{header.version} for {self.ppo_cfg.num_updates} updates")
        return None

    def drain(self) -> None:
        if self.proc is None:
            return
        log = self.node.get_logger()
        while True:
            try:
                item = self.updates.get_nowait()
            except queue.Empty:
                return
            if item is None:
                log.info("observer training done")
                self.node.done = self.node.cfg.exit_when_done
            elif isinstance(item, Exception):
                log.error(f"observer training failed: {item}")
            elif isinstance(item, Switched):
                log.info(f"switched to reward model v{item.version}")
            else:
                self._on_update(item)

    def _on_update(self, u: ObserverUpdate) -> None:
        n, node, ev = self.ppo_cfg.num_updates, self.node, u.evaluation
        node.metrics.write(update=u.index, env_steps=u.env_steps, reward_model=u.version,
                           steps_per_second=u.steps_per_second, return_mean=ev.sampled if ev else math.nan,
                           mean_action_return=ev.mean_action if ev else math.nan, loss=u.losses,
                           seconds=u.timings)  # fmt: skip
        pace = f"{u.steps_per_second:.0f} steps/s, ETA {eta_s(u.index, n, time.monotonic() - self.t0):.0f} s"
        if ev is None:
            node.get_logger().info(f"observer update {u.index}/{n}: {pace}")
            return
        node.publish_progress(self.run_id, u.version, self.num_policies, u.index, u.env_steps,
                              (ev.sampled, ev.sampled_std), node.cfg.eval_episodes, u.bc.sampled, ev.mean_action,
                              u.bc.mean_action)  # fmt: skip
        node.get_logger().info(f"observer update {u.index}/{n}: true return {ev.sampled:.1f} +- {ev.sampled_std:.1f}, "
                               f"on the mean action {ev.mean_action:.1f} (BC {u.bc.sampled:.1f}, mean action "
                               f"{u.bc.mean_action:.1f}); {pace}")  # fmt: skip

    def close(self) -> None:
        if self.proc is not None:
            self.stop.set()  # seen between updates; an update mid-way is not worth waiting for
            self.proc.join(timeout=10)
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(timeout=5)


class ObserverPolicyNode(Node):
    """Verifies each RewardModel (checksums, run, version) and hands it to its backend (GridPolicy,
    PPOPolicy); refusals are logged and counted, progress goes out on ObserverProgress."""

    def __init__(self, **node_kwargs):
        super().__init__("observer_policy", **node_kwargs)
        self.cfg = declare_config(self, ObserverPolicyConfig)
        self.backend = None
        if help_requested():  # --help: the parameters only (no env probe, no subscription)
            if self.cfg.env_id != "gridworld":
                declare_config(self, PPOConfig, overrides=PPO_DEFAULTS)
            self.done = True
            return
        self.backend = GridPolicy(self) if self.cfg.env_id == "gridworld" else PPOPolicy(self)
        self.done = False
        self.metrics = MetricsLog(Path(self.cfg.metrics_dir) / "observer_policy.csv" if self.cfg.metrics_dir else None)
        self.version = 0
        self.history: list[ObserverProgress] = []
        self.refusals: Counter[str] = Counter()  # by reason (REFUSE_REASONS)
        self.accepted_models = 0
        self.progress = self.create_publisher(ObserverProgress, OBSERVER_PROGRESS_TOPIC, PROGRESS_QOS)
        self.pending: RewardModel | None = None  # the newest model held while waiting for progress subscribers
        self.create_subscription(RewardModel, REWARD_MODEL_TOPIC, self.on_message, LATCHED_QOS)
        self.create_service(ObserverPolicyStatus, POLICY_STATUS_SERVICE, self.on_status)
        self.create_timer(0.02, self._drain)
        self.get_logger().info(f"waiting for reward models on {REWARD_MODEL_TOPIC}")

    @property
    def proc(self):  # the PPO child (MuJoCo), None before the first usable model
        return getattr(self.backend, "proc", None)

    @property
    def policy(self) -> np.ndarray | None:  # the grid world's current policy
        return getattr(self.backend, "policy", None)

    @property
    def refused(self) -> int:  # every reward model refused so far
        return sum(self.refusals.values())

    def _refuse(self, msg: RewardModel, reason: str, why: str) -> None:
        assert reason in REFUSE_REASONS, reason
        self.get_logger().error(f"refused reward model v{msg.version} of run {msg.run_id!r} ({reason}): {why}")
        self.refusals[reason] += 1  # after the log line: a watcher of the count finds the line written

    def on_status(self, request, response):
        response.version, response.accepted_models = self.version, self.accepted_models
        response.refused_reasons = list(REFUSE_REASONS)
        response.refused_counts = [self.refusals[r] for r in REFUSE_REASONS]
        response.progress_messages = len(self.history)
        return response

    def _waiting(self) -> bool:
        # Progress is volatile (transient-local history did not always reach a late subscriber with
        # Fast DDS 2.14 here), so a demo can ask the node to wait for its watcher.
        return self.progress.get_subscription_count() < self.cfg.wait_for_progress_subscribers

    def on_message(self, msg: RewardModel) -> None:
        """A RewardModel from the topic: taken now, or held while the node waits (the newest only,
        so a long wait holds one model, not every one sent)."""
        newest = max(self.version, self.pending.version if self.pending is not None else 0)
        if self._refused_at_door(msg, newest):  # a foreign or older model never supersedes a held one
            return
        if self.pending is not None:
            self._refuse(self.pending, "superseded", f"v{msg.version} arrived while waiting for progress subscribers")
        self.pending = msg
        if not self._waiting():
            self._take_pending()

    def _take_pending(self) -> None:
        msg, self.pending = self.pending, None
        self.on_model(msg)

    def _drain(self) -> None:
        if self._waiting():
            return
        if self.pending is not None:
            self._take_pending()
        self.backend.drain()

    def _refused_at_door(self, msg: RewardModel, newest: int) -> bool:
        if self.cfg.run_id and msg.run_id != self.cfg.run_id:
            self._refuse(msg, "foreign_run", f"following {self.cfg.run_id!r}")
        elif msg.version <= newest:
            self._refuse(msg, "not_newer", f"not newer than v{newest}")
        else:
            return False
        return True

    def on_model(self, msg: RewardModel) -> None:
        if self._refused_at_door(msg, self.version):
            return None
        try:
            header, tensors, policy = msg_to_reward_model(msg)
        except CheckpointError as e:
            return self._refuse(msg, "checksum" if isinstance(e, ChecksumMismatch) else "malformed", str(e))
        except Exception as e:  # a decoder error not wrapped as CheckpointError: still a bad message
            return self._refuse(msg, "malformed", f"{type(e).__name__}: {e}")
        try:
            refusal = self.backend.take(header, tensors, policy)
        except Exception as e:  # one bad model must not end the node (the timer would raise): it keeps its previous
            return self._refuse(msg, "unusable", f"{type(e).__name__}: {e}")
        if refusal is not None:
            return self._refuse(msg, *refusal)
        self.accepted_models += 1

    def publish_progress(self, run_id, version, num_policies, update, env_steps, ret, episodes, bc, mean_action,
                         bc_mean_action=math.nan):  # fmt: skip
        p = ObserverProgress(
            header=Header(stamp=self.get_clock().now().to_msg()), run_id=run_id, reward_model_version=version,
            reward_model_num_policies=num_policies, update_index=update, env_steps=env_steps, return_mean=ret[0],
            return_std=ret[1], num_episodes=episodes, bc_return_mean=bc, mean_action_return_mean=mean_action,
            bc_mean_action_return_mean=bc_mean_action,
        )  # fmt: skip
        self.history.append(p)
        self.progress.publish(p)

    def close(self) -> None:
        if self.backend is None:  # --help
            return
        self.metrics.close()
        self.backend.close()


def main(args=None):
    raise SystemExit(spin_node(ObserverPolicyNode, args))
