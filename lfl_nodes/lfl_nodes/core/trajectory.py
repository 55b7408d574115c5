"""The observer's unit of data: the steps ONE learner policy produced on ONE environment.

It is exactly what the learner publishes (as TrajectoryChunk messages) and what Algorithm 1
consumes. There are no rewards in it on purpose.
"""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass, field

import numpy as np

from lfl_nodes.core.normalization import RunningMeanStd

RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
UINT32_MAX = 2**32 - 1  # TrajectoryChunk's policy_index, env_index, num_states, num_actions are uint32


def check_run_id(run_id: str) -> str:
    """A run id is a directory name on the observer's disk: ASCII letters, digits, _ . -, not
    starting with a dot (no "..") and at most 128 characters. Raises TrajectoryError."""
    if not RUN_ID.fullmatch(run_id):
        shown = run_id if len(run_id) <= 40 else run_id[:40] + "..."
        raise TrajectoryError("run_id", f"{shown!r} is not a usable run id (A-Z a-z 0-9 _ . -, not starting with "
                              ". , at most 128 characters)")  # fmt: skip
    return run_id


@dataclass
class ChunkLimits:
    """The largest chunk an observer accepts (checked before anything is stored or sized from it):
    an observer sizes its fits from the chunks it takes, and the defaults are far above any task
    here but below what would exhaust a machine."""

    max_obs_dim: int = 65_536  # largest observation dimension of a chunk (Humanoid: 348)
    max_act_dim: int = 65_536  # largest action dimension of a chunk (Humanoid: 17)
    max_steps: int = 1_048_576  # most steps in one chunk (the learner's chunk_steps: 2048)
    # Most discrete states (the grid world: 25). The tabular fit holds (S, A, S) float64 arrays:
    # 1024 states x 64 actions is 512 MiB each.
    max_states: int = 1024
    max_actions: int = 64  # most discrete actions of a chunk (the grid world: 4)
    max_chunk_bytes: int = 268_435_456  # most bytes of arrays in one chunk (256 MiB)
    # Over a policy's chunks: most steps of one (policy, env) trajectory (the learner sends 2048),
    # and most trajectories in progress at once (one per env of a policy: the learner has 32).
    max_trajectory_steps: int = 16_777_216
    max_open_trajectories: int = 4096

    def __post_init__(self):
        for name in ("max_obs_dim", "max_act_dim", "max_steps", "max_states", "max_actions", "max_chunk_bytes",
                     "max_trajectory_steps", "max_open_trajectories"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def check(self, piece: Trajectory) -> None:
        """Raise TrajectoryError naming the first size of ``piece`` over its limit."""
        for name, value, limit in (
            ("num_steps", piece.num_steps, self.max_steps),
            ("obs_dim", piece.obs_dim, self.max_obs_dim),
            ("act_dim", piece.act_dim, self.max_act_dim),
            ("num_states", piece.num_states, self.max_states),
            ("num_actions", piece.num_actions, self.max_actions),
            ("chunk_bytes", piece.nbytes, self.max_chunk_bytes),
        ):
            if value > limit:
                raise TrajectoryError(name, f"{value} is over this observer's max_{name.removeprefix('num_')} "
                                      f"{limit}")  # fmt: skip


class TrajectoryError(ValueError):
    """A trajectory (or a message carrying one) is inconsistent. ``field`` names the culprit."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


@dataclass
class Trajectory:
    """Steps of one policy on one env.

    Shapes: observations, next_observations (T, obs_dim) float32; actions (T, act_dim) float32;
    terminated, truncated (T,) bool. Discrete spaces store indices as float32 with dim 1 and
    set ``num_states`` / ``num_actions`` > 0. ``next_observations[t]`` is the true s' of step t,
    also where the episode ended there (never the next episode's first state).
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    policy_index: int = 0
    env_index: int = 0
    num_states: int = 0
    num_actions: int = 0
    obs_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obs_var: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obs_count: float = 0.0

    @property
    def norm(self) -> RunningMeanStd | None:
        """The statistics the policy acted on; None where the learner sent none (raw observations)."""
        return RunningMeanStd.of(self.obs_mean, self.obs_var, self.obs_count) if self.obs_mean.size else None

    @property
    def num_steps(self) -> int:
        return int(self.observations.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of its arrays."""
        names = ("observations", "next_observations", "actions", "terminated", "truncated", "obs_mean", "obs_var")
        return sum(np.asarray(getattr(self, n)).nbytes for n in names)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    def validate(self) -> Trajectory:
        """Raise TrajectoryError naming the first inconsistent field; return self."""
        if self.observations.ndim != 2:
            raise TrajectoryError("observations", f"expected 2-D, got shape {self.observations.shape}")
        t, d = self.observations.shape
        if t == 0:
            raise TrajectoryError("num_steps", "a chunk needs at least one step")
        if d == 0:
            raise TrajectoryError("obs_dim", "must be >= 1")
        # rosidl refuses an out-of-range uint32 with an AssertionError: name the field here instead.
        for name in ("policy_index", "env_index", "num_states", "num_actions"):
            v = getattr(self, name)
            try:
                ok = 0 <= operator.index(v) <= UINT32_MAX  # int or numpy integer; not a float
            except TypeError:
                ok = False
            if not ok:
                raise TrajectoryError(name, f"must be an integer in [0, {UINT32_MAX}], got {v!r}")
        try:
            count = float(self.obs_count)
        except (TypeError, ValueError):
            count = math.nan
        if not (math.isfinite(count) and count >= 0):
            raise TrajectoryError("obs_count", f"must be finite and >= 0, got {self.obs_count!r}")
        if self.actions.ndim != 2 or self.actions.shape[0] != t or self.actions.shape[1] == 0:
            raise TrajectoryError("actions", f"expected shape ({t}, act_dim>0), got {self.actions.shape}")
        if self.next_observations.shape != (t, d):
            raise TrajectoryError("next_observations", f"expected shape {(t, d)}, got {self.next_observations.shape}")
        for name in ("terminated", "truncated"):
            if getattr(self, name).shape != (t,):
                raise TrajectoryError(name, f"expected shape ({t},), got {getattr(self, name).shape}")
        for name in ("observations", "next_observations", "actions"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise TrajectoryError(name, "contains NaN or inf")
        for name, n, dim in (
            ("observations", self.num_states, d),
            ("actions", self.num_actions, self.act_dim),
        ):
            if n > 0:
                if dim != 1:
                    raise TrajectoryError(name, f"discrete (n={n}) needs dim 1, got {dim}")
                arrays = [self.observations, self.next_observations] if name == "observations" else [self.actions]
                for a in arrays:
                    if a.size and (a.min() < 0 or a.max() >= n or np.any(a != np.round(a))):
                        raise TrajectoryError(name, f"discrete indices must be integers in [0, {n})")
        for name in ("obs_mean", "obs_var"):
            size = getattr(self, name).size
            if size not in (0, d):
                raise TrajectoryError(name, f"expected length 0 or obs_dim={d}, got {size}")
        if self.obs_mean.size != self.obs_var.size:
            raise TrajectoryError("obs_var", "obs_mean and obs_var lengths differ")
        if not (np.all(np.isfinite(self.obs_mean)) and np.all(np.isfinite(self.obs_var))):
            raise TrajectoryError("obs_mean", "normalisation statistics contain NaN or inf")
        if np.any(self.obs_var < 0):
            raise TrajectoryError("obs_var", "a variance is negative")
        return self

    def split(self, max_steps: int) -> list[Trajectory]:
        """Consecutive pieces of at most ``max_steps`` steps (at least one, even when empty)."""
        if max_steps <= 0:
            raise ValueError("max_steps must be > 0")
        starts = range(0, max(self.num_steps, 1), max_steps)
        return [self._slice(s, s + max_steps) for s in starts]

    def _slice(self, a: int, b: int) -> Trajectory:
        return Trajectory(
            self.observations[a:b], self.next_observations[a:b], self.actions[a:b],
            self.terminated[a:b], self.truncated[a:b], self.policy_index, self.env_index,
            self.num_states, self.num_actions, self.obs_mean, self.obs_var, self.obs_count,
        )  # fmt: skip

    @staticmethod
    def concatenate(parts: list[Trajectory]) -> Trajectory:
        """Inverse of ``split``: join pieces in order (metadata from the first)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        p0 = parts[0]
        return Trajectory(
            np.concatenate([p.observations for p in parts]),
            np.concatenate([p.next_observations for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.truncated for p in parts]),
            p0.policy_index, p0.env_index, p0.num_states, p0.num_actions,
            p0.obs_mean, p0.obs_var, p0.obs_count,
        )  # fmt: skip
