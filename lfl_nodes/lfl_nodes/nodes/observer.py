"""observer node: buffers the learner's per-policy trajectories and runs Algorithm 1 on them.

Every chunk is validated; a bad one is counted by reason and dropped with a log line. Accepted
chunks are stored in ``output_dir`` before anything else happens to them, so a restarted observer
reloads them (and its checkpoints) and loses none. Fits run in a worker thread; the executor only
polls for the result, so callbacks keep flowing while Algorithm 1 runs.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from rclpy.node import Node

from lfl_msgs.msg import RewardModel, TrajectoryChunk
from lfl_msgs.srv import ObserverStatus, TriggerInference
from lfl_nodes.core.algorithm1 import Algorithm1Config
from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
from lfl_nodes.core.buffer import REJECT_REASONS, ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.checkpoint import (
    CheckpointError,
    check_reward_model,
    check_writable_dir,
    checkpoint_files,
    checkpoint_headers,
    highest_version,
    load_checkpoint,
    save_checkpoint,
)
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.faults import kill_point
from lfl_nodes.core.metrics import MetricsLog
from lfl_nodes.core.reward_fitting import ALGORITHMS, fit_reward_model
from lfl_nodes.core.trajectory import ChunkLimits, TrajectoryError, check_run_id
from lfl_nodes.core.trajectory_store import load_chunk, save_chunk, stored_chunks, stored_runs
from lfl_nodes.core.trex import TrexConfig
from lfl_nodes.core.vector_env import check_env_id, env_dims
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    MAX_TIMER_S,
    REWARD_MODEL_TOPIC,
    STATUS_SERVICE,
    TRAJECTORY_QOS,
    TRAJECTORY_TOPIC,
    TRIGGER_SERVICE,
    declare_config,
    help_requested,
    spin_node,
)
from lfl_nodes.nodes.conversions import chunk_to_trajectory, reward_model_to_msg


@dataclass
class ObserverNodeConfig:
    """Observer node settings (Algorithm 1's own settings come from its config dataclass)."""

    env_id: str = "gridworld"  # the learner's env, recorded in the RewardModel
    run_id: str = ""  # follow this learner run; "" = the first run seen (or the stored one)
    env_index: int = -1  # observe only this env index; -1 = every env
    output_dir: str = "out/observer"  # chunks/ and checkpoints/ live here
    fit_every: int = 1  # fit after this many newly completed policies (0 = never by count)
    fit_period_s: float = 0.0  # also fit on this timer when new data arrived (0 = off)
    window: int = 0  # fit on the last W complete policies (0 = all); only these are kept in memory
    min_policies: int = 2  # a fit needs at least this many complete policies
    # The reward learner for continuous actions: lfl (Algorithm 1, neural_* settings) or trex_time
    # (T-REX with time-order preferences, trex_* settings; its clone fitted as Algorithm 1's).
    # docs/results/table3.md compares them.
    algorithm: str = "lfl"

    def __post_init__(self):
        check_range(self, "fit_every window min_policies", 0)
        if self.window == 1:  # one policy shows no improvement: every fit would fail
            raise ValueError("window must be 0 (all) or >= 2, got 1")
        if self.window and self.min_policies > self.window:  # a fit would never start
            raise ValueError(f"min_policies must be <= window, got {self.min_policies} > {self.window}")
        if self.run_id:
            check_run_id(self.run_id)  # a directory name on disk: refused here, not at the first chunk
        check_range(self, "fit_period_s", 0, MAX_TIMER_S)  # a timer's period must fit in int64 nanoseconds
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        if self.env_index < -1:
            raise ValueError(f"env_index must be -1 (every env) or an index, got {self.env_index}")
        check_env_id(self.env_id)  # a typo would otherwise let the first chunk set the dims
        check_writable_dir(self.output_dir)  # found here, not by a crash at the first chunk


class ObserverNode(Node):
    def __init__(self, **node_kwargs):
        """``node_kwargs`` go to rclpy's Node (context, parameter_overrides, ...)."""
        super().__init__("observer", **node_kwargs)
        self.cfg = declare_config(self, ObserverNodeConfig)
        self.alg_cfg = declare_config(self, TabularAlgorithm1Config)
        self.neural_cfg = declare_config(self, Algorithm1Config, prefix="neural_")  # MuJoCo: neural_gamma, ...
        self.trex_cfg = declare_config(self, TrexConfig, prefix="trex_")
        limits = declare_config(self, ChunkLimits)  # max_states, max_chunk_bytes, ...
        self.worker: ThreadPoolExecutor | None = None
        if help_requested():  # --help: the parameters only; output_dir is not read (no restore, no quarantine)
            self.done = True
            return
        out = Path(self.cfg.output_dir)
        self.chunk_dir, self.ckpt_dir = out / "chunks", out / "checkpoints"
        self.quarantine_dir = out / "quarantine"
        self.metrics = MetricsLog(out / "metrics" / "algorithm1.csv")  # one row per fit
        # A row per progress report of a running fit (about every 5 s) and per phase's end: the loss
        # curve of each phase (written on the worker thread, its only writer).
        self.fit_curve = MetricsLog(out / "metrics" / "algorithm1_progress.csv")
        self.fits_started = 0  # numbers the fits in it, cancelled and failed ones included
        self.fits_failed = 0  # raised, or gave a model that is not finite: nothing saved or published
        self.fit_seconds: dict[str, float] = {}
        # A fit on the last `window` policies never reads older ones: they stay on disk only.
        self.buffer = TrajectoryBuffer(self.cfg.run_id, self.cfg.env_index, self._env_dims(), self.cfg.window, limits)
        self.version = 0
        self.latest_msg: RewardModel | None = None
        self.fitted_on: tuple[int, ...] = ()
        self.new_complete = 0
        self.pending_window: int | None = None
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="algorithm1")
        self.cancel = threading.Event()  # set on shutdown: a running fit stops within 25 optimiser steps
        self.future: Future | None = None
        self.fit_started = 0.0

        self.model_pub = self.create_publisher(RewardModel, REWARD_MODEL_TOPIC, LATCHED_QOS)
        self._restore()
        self.create_subscription(TrajectoryChunk, TRAJECTORY_TOPIC, self.on_chunk, TRAJECTORY_QOS)
        self.create_service(ObserverStatus, STATUS_SERVICE, self.on_status)
        self.create_service(TriggerInference, TRIGGER_SERVICE, self.on_trigger)
        self.create_timer(0.02, self._poll_worker)
        if self.cfg.fit_period_s > 0:
            self.create_timer(self.cfg.fit_period_s, self._on_fit_timer)
        self.get_logger().info(
            f"observing {TRAJECTORY_TOPIC} (run {self.buffer.run_id or 'any'}), output {out}, "
            f"fit every {self.cfg.fit_every} policies, window {self.cfg.window or 'all'}"
        )

    def _env_dims(self) -> tuple[int, int, int, int] | None:
        """(obs_dim, act_dim, num_states, num_actions) of env_id: a chunk of another shape is refused
        (inconsistent_dims) before it can size a fit. None for a registered env that does not build
        here (an unknown env_id is refused at start, by the config)."""
        try:
            return env_dims(self.cfg.env_id)
        except Exception as e:  # a missing dependency, ...: the first chunk decides
            self.get_logger().warning(f"cannot make {self.cfg.env_id} ({type(e).__name__}); its dims come from "
                                      f"the first chunk")  # fmt: skip
            return None

    # ---- restart ---------------------------------------------------------------------------
    def _restore(self) -> None:
        """Reload the newest checkpoint that verifies and every stored chunk that does. What does not
        verify is moved to output_dir/quarantine/ (named in the log), never used or overwritten:
        versions continue after the highest number on disk, readable or not."""
        for d in (self.chunk_dir, self.ckpt_dir):  # half-written files of a killed run
            for tmp in d.rglob(".*.tmp") if d.exists() else ():
                tmp.unlink()
                self.get_logger().warning(f"removed the half-written {tmp}")
        # Payloads whose header was never written (the header goes last): a checkpoint cut short.
        headed = {p.stem for p in self.ckpt_dir.glob("reward_v*.json")}
        orphans = [
            p for p in self.ckpt_dir.glob("reward_v*.safetensors") if p.stem.removesuffix("_policy") not in headed
        ]
        if orphans:
            self._quarantine(sorted(orphans), CheckpointError("payloads without their header (a write cut short)"))
        self.version = max(highest_version(self.ckpt_dir), highest_version(self.quarantine_dir))
        for ckpt in reversed(checkpoint_headers(self.ckpt_dir)):
            try:
                header, weights, policy = load_checkpoint(ckpt)
                msg = reward_model_to_msg(header, weights, policy)
            # A header the checks let through but the message refuses (rosidl raises AssertionError
            # or OverflowError for an out-of-range field) is as corrupt as one they refuse.
            except (CheckpointError, ValueError, TypeError, AssertionError, OverflowError) as e:
                error = e if isinstance(e, CheckpointError) else CheckpointError(f"{ckpt}: {type(e).__name__}: {e}")
                self._quarantine(checkpoint_files(ckpt), error)
                continue
            self.fitted_on = tuple(header.policy_indices)
            self.latest_msg = msg
            self.model_pub.publish(self.latest_msg)
            self.buffer.run_id = self.buffer.run_id or header.run_id
            self.get_logger().info(f"restored reward model v{header.version} from {ckpt}")
            break
        live_rejects = self.buffer.rejected.copy()  # what restoring refuses is no live reject
        runs = [self.buffer.run_id] if self.buffer.run_id else stored_runs(self.chunk_dir)[-1:]
        restored = 0
        for run in runs:
            if not (self.chunk_dir / run).is_dir():
                continue
            for path in stored_chunks(self.chunk_dir, run):
                try:
                    run_id, index, last, piece = load_chunk(path)
                    self.buffer.add(run_id, index, last, piece)
                    restored += 1
                except CheckpointError as e:
                    self._quarantine([path], e)
                except ChunkRejected as e:
                    self.get_logger().error(f"not restoring {path}: {e}")
        self.buffer.rejected = live_rejects
        if restored:
            self.get_logger().info(
                f"restored {restored} chunks of run {self.buffer.run_id}: policies {self.buffer.complete_policies()}"
            )
            if tuple(self.buffer.complete_policies()) != self.fitted_on:
                self.request_fit()

    # ---- input -----------------------------------------------------------------------------
    def on_chunk(self, msg: TrajectoryChunk) -> None:
        kill_point("receive")
        try:
            piece = chunk_to_trajectory(msg)
            # Stored before the buffer takes it: whoever sees it counted (a status call, a test
            # thread) finds it on disk, and a chunk that cannot be stored is not taken.
            store = lambda: save_chunk(self.chunk_dir, msg.run_id, msg.chunk_index, msg.last_chunk, piece)  # noqa: E731
            done = self.buffer.add(msg.run_id, msg.chunk_index, msg.last_chunk, piece, on_accept=store)
        except TrajectoryError as e:
            self.get_logger().warning(f"dropped chunk (policy {msg.policy_index}): {self.buffer.reject_malformed(e)}")
            return
        except ChunkRejected as e:
            self.get_logger().warning(f"dropped chunk (policy {msg.policy_index}): {e}")
            return
        if done is None:
            return
        self.new_complete += 1
        self.get_logger().info(
            f"policy {done.policy_index} complete ({done.num_steps} steps); "
            f"{len(self.buffer.complete_policies())} policies buffered"
        )
        if self.cfg.fit_every > 0 and self.new_complete >= self.cfg.fit_every:
            self.request_fit()

    def _on_fit_timer(self) -> None:
        if tuple(self.buffer.complete_policies()) != self.fitted_on:
            self.request_fit()

    def _quarantine(self, paths: list[Path], error: Exception) -> None:
        self.quarantine_dir.mkdir(parents=True, exist_ok=True)
        for p in paths:
            p.replace(self.quarantine_dir / f"{p.parent.name}_{p.name}")
        self.get_logger().error(f"quarantined {[p.name for p in paths]} to {self.quarantine_dir}: {error}")

    # ---- Algorithm 1 in a worker ------------------------------------------------------------
    def request_fit(self, window: int | None = None) -> bool:
        """Start a fit now, or after the running one. False when there is too little data."""
        window = self.cfg.window if window is None else window
        if len(self.buffer.complete_policies()) < max(2, self.cfg.min_policies):
            return False
        if self.future is not None:
            self.pending_window = window
            return True
        trajectories = self.buffer.trajectories(window)
        self.new_complete = 0
        self.fit_started = time.monotonic()
        self.future = self.worker.submit(self._fit, trajectories, self.alg_cfg, self.buffer.run_id)
        return True

    def _fit(self, trajectories, cfg, run_id):
        self.fit_seconds = {}
        self.fits_started += 1
        fit_number = self.fits_started

        def progress(phase: str, seconds: float, done: bool, at) -> None:  # on the worker thread (its logger is safe)
            if done:
                self.fit_seconds[phase] = seconds
            nan = math.nan
            try:  # a full disk must not fail the fit
                self.fit_curve.write(fit=fit_number, phase=phase, seconds=seconds, done=int(done),
                                     step=at.step if at else nan, steps=at.steps if at else nan,
                                     loss=at.loss if at else nan)  # fmt: skip
            except OSError as e:
                self.get_logger().warning(f"algorithm1_progress.csv not written: {e}")
            what = "done in" if done else "running,"
            where = f" ({at})" if at is not None else ""  # the running fit's step and ETA
            self.get_logger().info(f"{name} on {len(trajectories)} policies: {phase} {what} {seconds:.1f} s{where}")

        name = "Algorithm 1" if self.cfg.algorithm == "lfl" else "T-REX"
        return fit_reward_model(trajectories, run_id, self.cfg.env_id, tabular=cfg, neural=self.neural_cfg,
                                should_stop=self.cancel.is_set, progress=progress, algorithm=self.cfg.algorithm,
                                trex=self.trex_cfg)  # fmt: skip

    def _poll_worker(self) -> None:
        if self.future is None or not self.future.done():
            return
        future, self.future = self.future, None
        try:
            header, weights, policy = future.result()
        except Exception as e:  # a failed fit must not take the node down
            self.fits_failed += 1
            name = "Algorithm 1" if self.cfg.algorithm == "lfl" else "T-REX"
            self.get_logger().error(f"{name} failed: {type(e).__name__}: {e}")
        else:
            self._publish_fit(header, weights, policy)
        if self.pending_window is not None:
            # The queued fit starts before the request is cleared: a watcher never sees neither.
            self.request_fit(self.pending_window)  # (self.future is None here: it starts now)
            self.pending_window = None

    def _publish_fit(self, header, weights, policy) -> None:
        header.version = self.version + 1
        try:  # a diverged fit (NaN weights, an infinite loss) is a failed fit: a restart would refuse it
            check_reward_model(header, weights, policy, f"reward model v{header.version}")
        except CheckpointError as e:
            self.fits_failed += 1
            self.get_logger().error(f"fit failed, nothing saved or published: {e}")
            return
        try:
            path = save_checkpoint(self.ckpt_dir, header, weights, policy)
        except (OSError, CheckpointError) as e:  # a full disk, the version taken: nothing published unsaved
            self.get_logger().error(f"reward model v{header.version} not saved, so not published: {e}")
            return
        self.version = header.version
        self.latest_msg = reward_model_to_msg(header, weights, policy)
        self.latest_msg.header.stamp = self.get_clock().now().to_msg()
        self.model_pub.publish(self.latest_msg)
        self.fitted_on = tuple(header.policy_indices)
        p = header.policy_indices
        try:
            self.metrics.write(version=self.version, policies=f"{p[0]}..{p[-1]}", num_policies=len(p),
                               seconds=time.monotonic() - self.fit_started, loss=header.losses,
                               phase_seconds=dict(self.fit_seconds))  # fmt: skip
        except OSError as e:
            self.get_logger().warning(f"metrics not written: {e}")
        self.get_logger().info(
            f"reward model v{self.version} on policies {header.policy_indices[0]}..{header.policy_indices[-1]} "
            f"({len(header.policy_indices)}) in {time.monotonic() - self.fit_started:.2f} s, "
            f"loss {header.losses}, saved {path.name}"
        )

    # ---- services --------------------------------------------------------------------------
    def on_status(self, request, response):
        b = self.buffer
        response.run_id = b.run_id
        response.complete_policies = b.complete_policies()
        response.partial_policies = b.partial_policies()
        response.buffered_steps = b.buffered_steps()
        response.rejected_reasons = list(REJECT_REASONS)
        response.rejected_counts = [b.rejected[r] for r in REJECT_REASONS]
        response.accepted_chunks = b.accepted_chunks
        response.latest_version = self.version
        response.inference_running = self.future is not None
        return response

    def on_trigger(self, request, response):
        busy = self.future is not None
        response.accepted = self.request_fit(request.window or None)
        response.next_version = self.version + (2 if busy else 1) if response.accepted else 0
        n = len(self.buffer.complete_policies())
        response.message = (
            ("queued after the running fit" if busy else "fit started")
            if response.accepted
            else f"need at least {max(2, self.cfg.min_policies)} complete policies, have {n}"
        )
        return response

    def close(self) -> None:
        if self.worker is None:  # --help
            return
        self.cancel.set()  # a fit's result could no longer be published: do not wait for it
        self.worker.shutdown(wait=True, cancel_futures=True)
        self.metrics.close()
        self.fit_curve.close()


def main(args=None):
    raise SystemExit(spin_node(ObserverNode, args))
