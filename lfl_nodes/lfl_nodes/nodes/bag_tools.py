"""Bag command-line tools and nodes: record, replay, info, and the offline observer.

bag_record   node: writes every lfl topic to a rosbag2 bag (MCAP by default)
bag_replay   node: publishes a bag's messages into the graph (ROS remapping with -r works)
bag_info     prints topics, counts, run ids, and steps per policy
bag_recover  rebuilds a complete bag from what a killed recording left (no metadata.yaml/summary)
(bag_observer, Algorithm 1 on a bag with no DDS, is nodes/bag_observer.py)
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass

from rclpy.duration import Duration
from rclpy.node import Node

import lfl_msgs.msg
from lfl_nodes.core.config_help import check_range
from lfl_nodes.nodes.bag_io import LFL_TOPICS, BagError, BagWriter, decoded_messages
from lfl_nodes.nodes.bag_recovery import recover_bag
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    MAX_TIMER_S,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
    TRAJECTORY_QOS,
    TRAJECTORY_TOPIC,
    apply_network_rule,
    declare_config,
    help_requested,
    spin_node,
)


def _qos(topic: str):
    return {TRAJECTORY_TOPIC: TRAJECTORY_QOS, REWARD_MODEL_TOPIC: LATCHED_QOS}.get(topic, PROGRESS_QOS)


def _msg_class(msgtype: str):
    return getattr(lfl_msgs.msg, msgtype.rsplit("/", 1)[-1])


# ---- recorder -------------------------------------------------------------------------------
@dataclass
class RecorderConfig:
    output: str = "out/bag"  # the bag directory (must not exist)
    storage: str = "mcap"  # mcap | sqlite3
    flush_period: float = 1.0  # s between flushes: what a kill (even -9) can lose; bag_recover gets the rest

    def __post_init__(self):
        if self.storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {self.storage!r}")
        check_range(self, "flush_period", 0, MAX_TIMER_S)  # a timer's period must fit in int64 nanoseconds


class BagRecorder(Node):
    """Raw subscriptions (the CDR bytes go into the bag untouched) on every lfl topic.

    One writer thread owns the bag: it opens, writes, flushes and closes it. Disk I/O then never
    blocks the executor, and sqlite3 (whose connection refuses every thread but its creator's) works
    whichever thread spins the node and whichever calls close(). If the writer fails (disk full, ...)
    the node stops with exit code 1 and counts nothing more."""

    def __init__(self, **node_kwargs):
        super().__init__("bag_record", **node_kwargs)
        self.cfg = declare_config(self, RecorderConfig)
        self.counts: Counter[str] = Counter()  # messages handed to the writer
        self.failed = ""  # the writer's error, once it failed
        self.done, self.exit_code = False, 0  # read by spin_node
        self._lock = threading.Lock()
        self._closed = self.done = help_requested()  # --help: the parameters only, no bag created
        if self.done:
            return
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        opened: queue.SimpleQueue = queue.SimpleQueue()
        # A daemon: a process that never calls close() exits instead of waiting on the queue.
        self._thread = threading.Thread(target=self._writer_loop, args=(opened,), name="bag_writer", daemon=True)
        self._thread.start()
        if isinstance(err := opened.get(), Exception):  # BagError: output exists, cannot create, ...
            self._thread.join()
            raise err
        for topic, msgtype in LFL_TOPICS.items():
            self.create_subscription(_msg_class(msgtype), topic, lambda raw, t=topic: self._write(t, raw), _qos(topic),
                                     raw=True)  # fmt: skip
        self.create_timer(5.0, self._report)
        self._flush_timer = None
        if self.cfg.flush_period > 0:
            self._flush_timer = self.create_timer(self.cfg.flush_period, lambda: self._put(_FLUSH))
        self.get_logger().info(f"recording {sorted(LFL_TOPICS)} to {self.cfg.output} ({self.cfg.storage})")

    def _writer_loop(self, opened: queue.SimpleQueue) -> None:
        try:
            writer = BagWriter(self.cfg.output, self.cfg.storage)
        except Exception as e:
            opened.put(e)
            return
        opened.put(None)
        try:
            with writer:
                while (item := self._queue.get()) is not None:
                    if item is _FLUSH:
                        writer.flush()
                    else:
                        writer.write(*item)
        except Exception as e:  # disk full, ...: stop the node; what was flushed stays recoverable
            self.failed = f"{type(e).__name__}: {e}"
            self.get_logger().error(f"bag writer failed, recording stopped: {self.failed} (bag_recover reads "
                                    f"what was flushed)")  # fmt: skip
            self.exit_code, self.done = 1, True

    def _put(self, item) -> bool:
        with self._lock:
            if self._closed or self.failed:
                return False
            self._queue.put(item)
            return True

    def _write(self, topic: str, raw: bytes) -> None:
        if self._put((topic, self.get_clock().now().nanoseconds, raw)):  # stamped on receipt
            self.counts[topic] += 1

    def _report(self) -> None:
        self.get_logger().info(f"recorded {dict(self.counts)}")

    def close(self) -> None:
        """Write what is queued, close the bag (metadata.yaml, MCAP summary); messages arriving
        afterwards are ignored. Idempotent, from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(None)
        if self._flush_timer is not None:
            self._flush_timer.cancel()
        self._thread.join()
        if self.failed:
            self.get_logger().error(f"{self.cfg.output} is incomplete: the writer failed ({self.failed})")
        else:
            self.get_logger().info(f"closed {self.cfg.output}: {dict(self.counts)}")


_FLUSH = object()


def record_main(args=None):
    raise SystemExit(spin_node(BagRecorder, args, expected=(BagError,)))


# ---- replay ---------------------------------------------------------------------------------
@dataclass
class ReplayConfig:
    bag: str = ""  # the bag directory to replay (required)
    rate: float = 0.0  # 0 = as fast as the subscribers take it; 1.0 = recorded timing
    start_policy: int = 0  # replay TrajectoryChunks from this policy index ...
    stop_policy: int = -1  # ... up to and including this one (-1 = to the end)
    wait_for_subscribers: int = 1  # trajectory subscribers to wait for before starting
    topics: str = ""  # comma-separated lfl topics to replay ("" = all of them)
    exit_when_done: bool = True  # stop the node after the last message

    def __post_init__(self):
        check_range(self, "rate start_policy wait_for_subscribers", 0)
        check_range(self, "stop_policy", -1)  # -1: to the end


class BagReplay(Node):
    def __init__(self, **node_kwargs):
        super().__init__("bag_replay", **node_kwargs)
        self.cfg = declare_config(self, ReplayConfig)
        self.done = help_requested()  # --help: the parameters are declared, nothing to open
        if self.done:
            return
        if not self.cfg.bag:
            raise ValueError("parameter 'bag' is required")
        topics = [t.strip() for t in self.cfg.topics.split(",") if t.strip()] or list(LFL_TOPICS)
        if unknown := sorted(set(topics) - set(LFL_TOPICS)):
            raise ValueError(f"parameter 'topics': {unknown} are not lfl topics {sorted(LFL_TOPICS)}")
        # Filtered up front, so that the recorded rate counts from the first message replayed. Every
        # message is decoded before anything is published: a bag with one that does not decode (a
        # bad CDR length, ...) is refused whole (BagError naming the file and the message's offset).
        self.messages = [m for m, msg in decoded_messages(self.cfg.bag, topics) if self._keep(m, msg)]
        self.pubs = {t: self.create_publisher(_msg_class(LFL_TOPICS[t]), t, _qos(t)) for t in topics}
        self.i = 0
        self.sent = 0
        self.t0 = None
        self.done = False
        self.timer = self.create_timer(0.001, self._tick)
        self.get_logger().info(f"replaying {len(self.messages)} messages from {self.cfg.bag}")

    def _keep(self, m, msg) -> bool:
        if m.topic != TRAJECTORY_TOPIC:
            return True
        k = msg.policy_index
        return k >= self.cfg.start_policy and (self.cfg.stop_policy < 0 or k <= self.cfg.stop_policy)

    def _tick(self) -> None:
        if self.t0 is None:
            traj = self.pubs.get(TRAJECTORY_TOPIC)
            if traj is not None and traj.get_subscription_count() < self.cfg.wait_for_subscribers:
                return
            self.t0 = time.monotonic()
        while self.i < len(self.messages):
            m = self.messages[self.i]
            if self.cfg.rate > 0:
                due = (m.timestamp - self.messages[0].timestamp) / 1e9 / self.cfg.rate
                if time.monotonic() - self.t0 < due:
                    return
            self.i += 1
            self.pubs[m.topic].publish(m.raw)  # bag bytes arrive typed on the other side
            self.sent += 1
            if self.cfg.rate > 0:
                return
        self.timer.cancel()
        for pub in self.pubs.values():
            pub.wait_for_all_acked(Duration(seconds=30))
        self.get_logger().info(f"replay done: {self.sent} messages")
        if self.cfg.exit_when_done:
            self.done = True


def replay_main(args=None):
    try:
        raise SystemExit(spin_node(BagReplay, args))
    except BagError as e:  # a bad bag: one clear line, not a traceback
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None


# ---- offline tools ---------------------------------------------------------------------------
def bag_summary(path: str) -> dict:
    counts: Counter[str] = Counter()
    runs: Counter[str] = Counter()
    steps: dict[tuple[str, int], int] = defaultdict(int)
    for m, c in decoded_messages(path):  # every message decoded: a bad one refuses the bag
        counts[m.topic] += 1
        if m.topic == TRAJECTORY_TOPIC:
            runs[c.run_id] += 1
            steps[(c.run_id, int(c.policy_index))] += int(c.num_steps)
    return {"topics": dict(counts), "runs": dict(runs), "steps_per_policy": dict(steps)}


def info_main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    ap = argparse.ArgumentParser(prog="bag_info", description="Summarise an lfl bag.")
    ap.add_argument("bag", help="the lfl bag to summarise")
    ns = ap.parse_args(args if args is not None else sys.argv[1:])
    try:
        s = bag_summary(ns.bag)
    except BagError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    try:
        print(f"bag: {ns.bag}")
        for topic, n in sorted(s["topics"].items()):
            print(f"  {topic:28s} {n:8d} messages  ({LFL_TOPICS.get(topic, '?')})")
        for run, n in s["runs"].items():
            pols = sorted(k for r, k in s["steps_per_policy"] if r == run)
            total = sum(v for (r, _), v in s["steps_per_policy"].items() if r == run)
            print(f"  run {run}: {n} chunks, policies {pols[0]}..{pols[-1]} ({len(pols)}), {total} steps")
            for k in pols:
                print(f"    policy {k:4d}: {s['steps_per_policy'][(run, k)]} steps")
        sys.stdout.flush()
    except BrokenPipeError:  # bag_info | head: the reader left, which is no error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit


def recover_main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    ap = argparse.ArgumentParser(prog="bag_recover", description=recover_bag.__doc__)
    ap.add_argument("bag", help="the killed recording's directory (left untouched)")
    ap.add_argument("--out", default="", help="the recovered bag (default: <bag>_recovered; must not exist)")
    ap.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="the recovered bag's format")
    ns = ap.parse_args(args if args is not None else sys.argv[1:])
    out = ns.out or ns.bag.rstrip("/") + "_recovered"
    try:
        n = recover_bag(ns.bag, out, ns.storage)
    except BagError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"recovered {n} messages from {ns.bag} into {out}")
