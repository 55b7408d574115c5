"""Env stepping on several cores: worker processes each step a contiguous share of the envs as a
gymnasium SyncVectorEnv, reading actions from and writing results into shared memory.

Written by hand because no kept library fits: gymnasium's AsyncVectorEnv runs one process per env
(32 processes on 2 cores, a pipe round trip per env per step; slower than SyncVectorEnv in
docs/results/ppo_throughput.md) and envpool's MuJoCo tasks are not gymnasium's v5. Each sub-env is
the same gymnasium env with the same seed as in a SyncVectorEnv, so observations, rewards and
episode ends are identical to it (tests/test_vector_env.py).
"""

from __future__ import annotations

import importlib
import json
import mmap
import os
import subprocess
import sys
import tempfile
import time
from multiprocessing.connection import Connection

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode


def make_sync_envs(env_id: str, n: int) -> gym.vector.VectorEnv:
    # Same-step autoreset: the step that ends an episode returns the true s' in info["final_obs"].
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})  # fmt: skip


def env_dims(env_id: str) -> tuple[int, int, int, int]:
    """(obs_dim, act_dim, num_states, num_actions) that chunks of ``env_id`` carry (the grid world:
    one discrete state and action index). Raises what gym.make raises for an env that does not build."""
    if env_id == "gridworld":
        from lfl_nodes.core.gridworld import make_gridworld

        w = make_gridworld()
        return (1, 1, w.num_states, w.num_actions)
    env = gym.make(env_id)
    try:
        return (int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)), 0, 0)
    finally:
        env.close()


def check_env_id(env_id: str) -> None:
    """ValueError unless ``env_id`` is ``gridworld`` or a Gymnasium id registered here (a
    ``module:Env-v0`` id imports its module first, as gym.make does), found at a node's start
    instead of by a crash or a silent wait later. Nothing is built: MuJoCo is not loaded."""
    if env_id == "gridworld":
        return
    module, _, name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        gym.spec(name)
    except (ImportError, gym.error.Error) as e:
        raise ValueError(f"env_id {env_id!r} is neither gridworld nor a registered Gymnasium env ({e})") from None


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_workers(num_envs: int) -> int:
    """One worker per core, each with at least 4 envs (fewer envs do not pay a process's start)."""
    return max(1, min(available_cores(), num_envs // 4))


class _Shared:
    """The arrays one ParallelVectorEnv shares with its workers, laid out in one memory-mapped file
    (in /dev/shm where it exists, so RAM). Workers are started with ``python -m`` rather than
    multiprocessing's spawn, which re-imports the caller's __main__ (a script without a main
    guard would start itself again)."""

    def __init__(self, path: str, n: int, obs_dim: int, act_dim: int, create: bool = False):
        layout = [("obs", np.float64, (n, obs_dim)), ("final", np.float64, (n, obs_dim)),
                  ("act", np.float32, (n, act_dim)), ("rew", np.float64, (n,)), ("term", np.uint8, (n,)),
                  ("trunc", np.uint8, (n,))]  # fmt: skip
        size = sum(np.dtype(t).itemsize * int(np.prod(s)) for _, t, s in layout)
        with open(path, "r+b") as f:
            if create:
                f.truncate(size)
            self._map = mmap.mmap(f.fileno(), size)
        # Plain ndarrays over the mapping: np.memmap views make every numpy operation on them (and
        # gymnasium's per-env action indexing) several times slower.
        offset = 0
        for name, dtype, shape in layout:
            count = int(np.prod(shape))
            setattr(self, name, np.frombuffer(self._map, dtype, count, offset).reshape(shape))
            offset += np.dtype(dtype).itemsize * count

    def step(self, envs, lo: int, hi: int) -> None:
        """Step envs lo..hi-1 with their actions from here and write what they return here."""
        obs, r, term, trunc, info = envs.step(self.act[lo:hi].astype(envs.single_action_space.dtype))
        self.obs[lo:hi], self.rew[lo:hi], self.term[lo:hi], self.trunc[lo:hi] = obs, r, term, trunc
        for i in np.flatnonzero(term | trunc):
            self.final[lo + i] = info["final_obs"][i]


# Waits spin this long before blocking. A core that blocks between steps is halted by the
# hypervisor here and comes back slow: lockstep stepping of two halves through blocking pipes
# was no faster than one process stepping all envs. Spinning keeps both cores busy for the
# rollout; a worker blocks again once the caller stops stepping (PPO's update phase).
SPIN_S = 0.005


def _await(conn: Connection) -> None:
    deadline = time.perf_counter() + SPIN_S
    while not conn.poll(0):
        if time.perf_counter() > deadline:
            conn.poll(None)
            return


def _worker_main(argv: list[str]) -> None:
    """Entry of one worker process: ``python -m lfl_nodes.core.vector_env '<json>'``."""
    spec = json.loads(argv[0])
    lo, hi = spec["lo"], spec["hi"]
    cmd = Connection(spec["cmd_fd"], writable=False)
    reply = Connection(spec["reply_fd"], readable=False)
    envs = make_sync_envs(spec["env_id"], hi - lo)
    sh = _Shared(spec["path"], spec["n"], spec["obs_dim"], spec["act_dim"])
    reply.send(None)  # attached: the parent may remove the file's name now
    try:
        while True:
            _await(cmd)
            op, arg = cmd.recv()
            if op == "step":
                sh.step(envs, lo, hi)
                reply.send(None)
            elif op == "reset":
                obs, _ = envs.reset(seed=arg)
                sh.obs[lo:hi] = obs
                reply.send(None)
            else:  # close
                break
    except (EOFError, KeyboardInterrupt, BrokenPipeError):  # the parent is gone or interrupted
        pass
    except Exception as e:  # the parent raises it at its next wait
        reply.send(f"env worker for envs {lo}..{hi - 1}: {type(e).__name__}: {e}")
    finally:
        envs.close()


class ParallelVectorEnv:
    """``num_envs`` copies of ``env_id`` stepped by ``num_workers`` processes, with same-step
    autoreset (true s' of an ending step in ``info["final_obs"]``) as ``make_sync_envs``.

    Only what PPO needs of gymnasium's VectorEnv: reset(seed=[...]), step(actions), close(),
    single_observation_space, single_action_space, num_envs.
    """

    def __init__(self, env_id: str, num_envs: int, num_workers: int):
        if not 1 <= num_workers <= num_envs:
            raise ValueError(f"num_workers must be in 1..num_envs ({num_envs}), got {num_workers}")
        probe = gym.make(env_id)
        self.single_observation_space, self.single_action_space = probe.observation_space, probe.action_space
        probe.close()
        if len(self.single_observation_space.shape) != 1 or len(self.single_action_space.shape) != 1:
            raise ValueError(f"{env_id}: ParallelVectorEnv needs flat Box observations and actions")
        self.num_envs = num_envs
        d, a = self.single_observation_space.shape[0], self.single_action_space.shape[0]
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, path = tempfile.mkstemp(prefix="lfl_vecenv_", dir=shm)
        os.close(fd)
        self._local = None
        self._conns: list[tuple[Connection, Connection]] = []
        self._procs: list[subprocess.Popen] = []
        try:
            self._sh = _Shared(path, num_envs, d, a, create=True)
            bounds = np.linspace(0, num_envs, num_workers + 1).round().astype(int)
            self._slices = [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            # Slice 0 is stepped here, between sending the actions and waiting for the others: the
            # caller's core is otherwise idle during a step, and one fewer pipe round trip (125 us here).
            self._local = make_sync_envs(env_id, self._slices[0][1])
            for lo, hi in self._slices[1:]:
                cmd_r, cmd_w = os.pipe()
                rep_r, rep_w = os.pipe()
                # Our ends are owned before Popen can fail, so that close() frees them either way.
                self._conns.append((Connection(cmd_w, readable=False), Connection(rep_r, writable=False)))
                spec = {"env_id": env_id, "lo": lo, "hi": hi, "n": num_envs, "obs_dim": d, "act_dim": a,
                        "path": path, "cmd_fd": cmd_r, "reply_fd": rep_w}  # fmt: skip
                try:
                    self._procs.append(subprocess.Popen([sys.executable, "-m", __name__, json.dumps(spec)],
                                                        pass_fds=(cmd_r, rep_w), env=env))  # fmt: skip
                finally:
                    os.close(cmd_r)
                    os.close(rep_w)
            self._wait()
        except BaseException:
            self.close()
            raise
        finally:
            os.unlink(path)  # the workers have it mapped (or failed): no file is left behind

    def _wait(self) -> None:
        errors = []
        for (_, rep), p in zip(self._conns, self._procs, strict=True):
            try:
                _await(rep)
                r = rep.recv()
            except EOFError:
                r = f"env worker pid {p.pid} exited (code {p.poll()})"
            if r is not None:
                errors.append(r)
        if errors:
            raise RuntimeError("; ".join(errors))

    def reset(self, seed: list[int] | None = None):
        part = lambda lo, hi: None if seed is None else [int(x) for x in seed[lo:hi]]  # noqa: E731
        for (c, _), (lo, hi) in zip(self._conns, self._slices[1:], strict=True):
            c.send(("reset", part(lo, hi)))
        lo, hi = self._slices[0]
        self._sh.obs[lo:hi] = self._local.reset(seed=part(lo, hi))[0]
        self._wait()
        return self._sh.obs.copy(), {}

    def step(self, actions: np.ndarray):
        self._sh.act[:] = actions
        for c, _ in self._conns:
            c.send(("step", None))
        lo, hi = self._slices[0]
        self._sh.step(self._local, lo, hi)
        self._wait()
        term, trunc = self._sh.term.astype(bool), self._sh.trunc.astype(bool)
        info = {}
        done = term | trunc
        if done.any():
            final = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = self._sh.final[i].copy()
            info = {"final_obs": final, "_final_obs": done}
        return self._sh.obs.copy(), self._sh.rew.copy(), term, trunc, info

    def close(self) -> None:
        if not (self._procs or self._conns) and self._local is None:
            return  # closed already (close() is also __del__'s)
        for c, _ in self._conns:
            try:
                c.send(("close", None))
            except OSError:
                pass
        for p in self._procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for pair in self._conns:
            for c in pair:
                c.close()
        self._procs, self._conns = [], []
        if self._local is not None:
            self._local.close()
            self._local = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def make_envs(env_id: str, n: int, workers: int = 1):
    """A vector env of n copies of env_id: in-process for workers == 1, else ParallelVectorEnv."""
    return make_sync_envs(env_id, n) if workers <= 1 else ParallelVectorEnv(env_id, n, workers)


if __name__ == "__main__":
    _worker_main(sys.argv[1:])
