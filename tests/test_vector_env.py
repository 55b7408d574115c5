"""Env stepping in worker processes (core/vector_env.py): the same steps as one SyncVectorEnv."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lfl_nodes.core.ppo import PPOConfig, train
from lfl_nodes.core.vector_env import ParallelVectorEnv, make_sync_envs


def _roll(envs, n: int, steps: int, seed: int):
    """Uniform random actions from a fixed stream; every output of every step."""
    obs, _ = envs.reset(seed=[seed + i for i in range(n)])
    rng = np.random.default_rng(seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = envs.step(rng.uniform(low, high, (n, low.shape[0])).astype(np.float32))
        done = term | trunc
        final = np.stack(info["final_obs"][done]) if done.any() else np.zeros((0, obs.shape[1]))
        out += [obs, r, term, trunc, final]
    return out


@pytest.mark.parametrize("workers", [2, 3])
def test_parallel_envs_step_exactly_like_one_sync_vector_env(workers):
    # Hopper terminates when it falls: resets and final observations happen within 300 steps.
    n, steps = 7, 300  # 7 envs over 3 workers: uneven shares
    sync = make_sync_envs("Hopper-v5", n)
    par = ParallelVectorEnv("Hopper-v5", n, workers)
    try:
        a, b = _roll(sync, n, steps, seed=5), _roll(par, n, steps, seed=5)
    finally:
        sync.close()
        par.close()
    ends = sum(int(x.sum()) for x in a[3::5]) + sum(int(x.sum()) for x in a[4::5])
    assert ends > 0, "the run must cover episode ends"
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape and np.array_equal(x, y)


def test_parallel_envs_leave_no_shared_file_and_no_process():
    before = set(Path("/dev/shm").glob("lfl_vecenv_*")) if Path("/dev/shm").is_dir() else set()
    par = ParallelVectorEnv("Pendulum-v1", 4, 2)
    procs = list(par._procs)
    assert all(p.poll() is None for p in procs)
    par.reset(seed=[0, 1, 2, 3])
    par.close()
    assert all(p.poll() is not None for p in procs)
    after = set(Path("/dev/shm").glob("lfl_vecenv_*")) if Path("/dev/shm").is_dir() else set()
    assert after == before


def test_a_worker_that_cannot_start_leaves_no_process_pipe_or_file(monkeypatch):
    """A failed start (here the second worker's Popen) raises, and what the first one opened is freed."""
    import os
    import subprocess

    real, started = subprocess.Popen, []

    def popen_once(*args, **kwargs):
        if started:
            raise OSError("no more processes")
        started.append(real(*args, **kwargs))
        return started[-1]

    shm = lambda: set(Path("/dev/shm").glob("lfl_vecenv_*")) if Path("/dev/shm").is_dir() else set()  # noqa: E731
    fds, files = set(os.listdir("/proc/self/fd")), shm()
    monkeypatch.setattr(subprocess, "Popen", popen_once)
    with pytest.raises(OSError, match="no more processes"):
        ParallelVectorEnv("Pendulum-v1", 6, 3)
    assert len(started) == 1 and started[0].poll() is not None  # the first worker was stopped
    assert set(os.listdir("/proc/self/fd")) <= fds and shm() == files


@pytest.mark.parametrize("threads", [0, 1])
def test_ppo_is_the_same_with_env_workers_and_deterministic_for_a_seed(threads):
    """With env workers the minibatch updates run the critic's forward and backward on a second
    thread (one torch thread each); the weights match the one-process run's bit for bit."""
    cfg = PPOConfig(env_id="Hopper-v5", num_envs=8, num_steps=256, num_minibatches=4, update_epochs=2, num_updates=2,
                    seed=3, torch_threads=threads)  # fmt: skip
    one, two, again = (list(train(replace(cfg, env_workers=w))) for w in (1, 2, 2))
    for x, y, z in zip(one, two, again, strict=True):
        assert x.episode_returns and x.episode_returns == y.episode_returns == z.episode_returns
        for field in ("observations", "next_observations", "actions", "terminated", "truncated"):
            assert np.array_equal(getattr(x.trajectory, field), getattr(y.trajectory, field))
            assert np.array_equal(getattr(y.trajectory, field), getattr(z.trajectory, field))
        for k in x.after.actor:
            assert torch.equal(x.after.actor[k], y.after.actor[k]) and torch.equal(y.after.actor[k], z.after.actor[k])
        assert set(x.timings) == {"env", "policy", "reward", "gae", "update", "other"}


def test_ppo_config_refuses_a_bad_device_or_worker_count():
    with pytest.raises(ValueError, match="device"):
        PPOConfig(device="tpu")
    with pytest.raises(ValueError, match="env_workers"):
        PPOConfig(env_workers=-1)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            PPOConfig(device="cuda")
        assert PPOConfig(device="auto").device == "auto"


@pytest.mark.parametrize(
    ("envs", "steps", "minibatches", "rows", "fewer"),
    [(1, 8, 16, "of 0 rows", 4), (2, 4, 8, "of 1 rows", 4), (1, 7, 3, "of 2 rows and a last one of 1", 1)],
)
def test_ppo_config_refuses_minibatches_of_fewer_than_two_rows(envs, steps, minibatches, rows, fewer):
    """0 rows crashed the learner's child process; 1 gave NaN advantages (the std of one row)."""
    with pytest.raises(ValueError, match=f"num_envs \\* num_steps / num_minibatches = .* minibatches {rows}"):
        PPOConfig(num_envs=envs, num_steps=steps, num_minibatches=minibatches)
    assert PPOConfig(num_envs=envs, num_steps=steps, num_minibatches=fewer).num_minibatches == fewer
