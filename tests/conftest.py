"""Shared fixtures: nodes spun in-process on a private context, and nodes as separate processes.

Every test that touches DDS gets its own ROS_DOMAIN_ID, and discovery stays on localhost.
"""

from __future__ import annotations

import atexit
import itertools
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from lfl_nodes.nodes.common import apply_network_rule

apply_network_rule()  # localhost discovery and the project's DDS profile, before any participant
# SB3's default logger makes an empty folder in /tmp per learn(): one folder for the run, removed at exit.
os.environ["SB3_LOGDIR"] = tempfile.mkdtemp(prefix="lfl-tests-sb3-")
atexit.register(shutil.rmtree, os.environ["SB3_LOGDIR"], ignore_errors=True)

ROOT = Path(__file__).resolve().parents[1]
PROCS = Path(__file__).resolve().parent / "procs"
_domain_ids = itertools.count((os.getpid() * 7) % 100)


def _next_domain_id() -> int:
    # Fast DDS ports overflow above 232; stay in 1..200 and skip 0 (a user's default domain).
    return 1 + next(_domain_ids) % 200


@pytest.fixture
def domain_id() -> int:
    return _next_domain_id()


class InProcessGraph:
    """Nodes on one SingleThreadedExecutor spun in a background thread, in a private context."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._started = False
        self.closed = False

    def _spin(self):
        from rclpy._rclpy_pybind11 import InvalidHandle
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except InvalidHandle:  # a node destroyed while close() stops the executor: only then
            if not self.closed:
                raise

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        if not self._started:
            self._thread.start()
            self._started = True
        return node

    def wait_for(self, predicate, timeout: float = 30.0, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.01)
        raise TimeoutError(f"timed out after {timeout} s waiting for {what}")

    def close(self):
        # The order that never crashed here: shutdown executor, join, destroy nodes, shutdown.
        self.closed = True
        self.executor.shutdown()
        if self._started:
            self._thread.join(timeout=10)
        for n in self.nodes:
            close = getattr(n, "close", None)
            if close is not None:
                close()
            n.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def graph(domain_id):
    g = InProcessGraph(domain_id)
    yield g
    g.close()


@pytest.fixture
def make_graph(domain_id):
    """Factory of in-process graphs on this test's domain (e.g. to restart a node cleanly)."""
    graphs = []

    def make() -> InProcessGraph:
        graphs.append(InProcessGraph(domain_id))
        return graphs[-1]

    yield make
    for g in graphs:
        if not g.closed:
            g.close()


class ProcessGraph:
    """Node processes with this test's ROS_DOMAIN_ID and localhost-only discovery."""

    def __init__(self, domain_id: int, tmp_path: Path):
        self.env = dict(os.environ)
        self.env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
        self.tmp_path = tmp_path
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, argv: list[str], name: str) -> subprocess.Popen:
        log = self.tmp_path / f"{name}.log"
        p = subprocess.Popen(
            argv,
            env=self.env,
            stdout=open(log, "w"),
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )
        self.procs.append((p, log))
        return p

    def python(self, script: str, *args: str, name: str | None = None) -> subprocess.Popen:
        return self.start([sys.executable, str(PROCS / script), *args], name or Path(script).stem)

    def python_module(self, module: str, *args: str, name: str | None = None) -> subprocess.Popen:
        """A node's own process, as its console script runs it: ``module``'s main()."""
        return self.start([sys.executable, "-c", f"from {module} import main; main()", *args], name or module)

    def wait_for_line(self, proc: subprocess.Popen, text: str, timeout: float = 60.0) -> None:
        log = next(lg for p, lg in self.procs if p is proc)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in log.read_text():
                return
            if proc.poll() is not None:
                raise RuntimeError(f"{log.name} exited with {proc.returncode}:\n{log.read_text()}")
            time.sleep(0.02)
        raise TimeoutError(f"{log.name} did not print {text!r} in {timeout} s:\n{log.read_text()}")

    def wait(self, proc: subprocess.Popen, timeout: float = 120.0) -> int:
        log = next(lg for p, lg in self.procs if p is proc)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise TimeoutError(f"{log.name} still running after {timeout} s:\n{log.read_text()}") from None

    def log(self, proc: subprocess.Popen) -> str:
        return next(lg for p, lg in self.procs if p is proc).read_text()

    def close(self):
        for p, _ in self.procs:
            if p.poll() is None:
                p.terminate()
        for p, _ in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def processes(domain_id, tmp_path):
    g = ProcessGraph(domain_id, tmp_path)
    yield g
    g.close()


def grid_reward_model(version: int = 1, run_id: str = "run", seed: int = 0):
    """A valid tabular RewardModel for the grid world, as the observer publishes one (a random
    reward and a uniform cloned policy: what observer_policy checks, not what a fit would give)."""
    import numpy as np

    from lfl_nodes.core.checkpoint import RewardHeader, encode_tensors
    from lfl_nodes.core.gridworld import make_gridworld
    from lfl_nodes.nodes.conversions import reward_model_to_msg

    w = make_gridworld()
    S, A = w.num_states, w.num_actions
    reward = np.random.default_rng(seed).standard_normal((S, A))
    header = RewardHeader(run_id=run_id, env_id="gridworld", version=version, policy_indices=[0, 1],
                          architecture={"kind": "tabular", "num_states": S, "num_actions": A},
                          losses={"nll": 1.0})  # fmt: skip
    return reward_model_to_msg(
        header, encode_tensors({"reward": reward}), encode_tensors({"policy": np.full((S, A), 1 / A)})
    )
