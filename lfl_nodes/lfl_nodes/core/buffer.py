"""The observer's trajectory buffer: chunks in, complete per-policy trajectories out.

Every chunk is either accepted or rejected with a reason that is counted, so a node can drop bad
input with a log line and keep serving. Reliable DDS delivers one publisher's chunks in order, so
a chunk that skips ahead is a fault (dropped, counted), not something to reorder.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lfl_nodes.core.trajectory import ChunkLimits, Trajectory, TrajectoryError, check_run_id

REJECT_REASONS = ("malformed", "foreign_run", "duplicate", "out_of_order", "inconsistent_dims", "wrong_env",
                  "too_large", "inconsistent_norm", "store_failed")  # fmt: skip


class ChunkRejected(Exception):
    def __init__(self, reason: str, detail: str):
        assert reason in REJECT_REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class _Partial:
    pieces: list[Trajectory] = field(default_factory=list)

    @property
    def next_index(self) -> int:
        return len(self.pieces)


class TrajectoryBuffer:
    """Per (policy_index, env_index) assembly of chunks of one learner run.

    ``run_id=""`` binds to the run of the first accepted chunk. ``env_index=-1`` keeps every env
    (each (policy, env) pair is its own trajectory); otherwise only that env is kept.
    """

    def __init__(self, run_id: str = "", env_index: int = -1, dims: tuple[int, int, int, int] | None = None,
                 keep: int = 0, limits: ChunkLimits | None = None):  # fmt: skip
        """``dims``: the (obs_dim, act_dim, num_states, num_actions) the observed env has, when known
        (else the first accepted chunk fixes them). ``keep`` > 0: only the last ``keep`` complete
        policies stay in memory (a fit on a window never reads older ones); older ones are still
        counted as complete and their chunks still refused as duplicates. ``limits``: the largest
        chunk taken (default ``ChunkLimits()``); a larger one is refused as ``too_large``."""
        self.run_id = run_id
        self.env_index = env_index
        self.partial: dict[tuple[int, int], _Partial] = {}
        self.complete: dict[tuple[int, int], Trajectory] = {}
        self.rejected: Counter[str] = Counter()
        self.accepted_chunks = 0
        self.dims: tuple[int, int, int, int] | None = dims
        self.keep = keep
        self.evicted: set[tuple[int, int]] = set()
        self.limits = limits or ChunkLimits()

    def add(
        self, run_id: str, chunk_index: int, last_chunk: bool, piece: Trajectory, on_accept=None
    ) -> Trajectory | None:
        """Accept a validated chunk; return the whole trajectory when this chunk completes it.

        Raises ChunkRejected (and counts it) otherwise. Nothing is changed by a rejected chunk.
        ``on_accept()`` runs once the chunk has passed every check and before the buffer or its
        counters change (the observer stores the chunk there): if it raises, nothing is changed.
        """
        try:
            done = self._add(run_id, chunk_index, last_chunk, piece, on_accept)
        except ChunkRejected as e:
            self.rejected[e.reason] += 1
            raise
        self.accepted_chunks += 1
        return done

    def reject_malformed(self, error: TrajectoryError) -> ChunkRejected:
        """Count a chunk the conversion layer refused; return the exception to log or raise."""
        self.rejected["malformed"] += 1
        return ChunkRejected("malformed", str(error))

    def _add(self, run_id, chunk_index, last_chunk, piece, on_accept):
        try:  # before anything is bound to it: it names a directory
            check_run_id(run_id)
        except TrajectoryError as e:
            raise ChunkRejected("malformed", str(e)) from None
        try:  # before its sizes can fix the run's dims or size a fit
            self.limits.check(piece)
        except TrajectoryError as e:
            raise ChunkRejected("too_large", str(e)) from None
        if self.run_id and run_id != self.run_id:
            raise ChunkRejected("foreign_run", f"run_id {run_id!r}, this observer follows {self.run_id!r}")
        if self.env_index >= 0 and piece.env_index != self.env_index:
            raise ChunkRejected("wrong_env", f"env_index {piece.env_index}, observing {self.env_index}")
        dims = (piece.obs_dim, piece.act_dim, piece.num_states, piece.num_actions)
        if self.dims is not None and dims != self.dims:
            raise ChunkRejected("inconsistent_dims", f"(obs, act, states, actions) {dims} != {self.dims}")
        key = (piece.policy_index, piece.env_index)
        if key in self.complete or key in self.evicted:
            raise ChunkRejected("duplicate", f"policy {key[0]} env {key[1]} is already complete")
        part = self.partial.get(key, _Partial())
        if chunk_index < part.next_index:
            raise ChunkRejected("duplicate", f"chunk {chunk_index} of policy {key[0]} env {key[1]} seen")
        if chunk_index > part.next_index:
            raise ChunkRejected(
                "out_of_order",
                f"chunk {chunk_index} of policy {key[0]} env {key[1]}, expected {part.next_index}",
            )
        steps = sum(p.num_steps for p in part.pieces) + piece.num_steps
        if steps > self.limits.max_trajectory_steps:  # a stream that never ends its trajectory
            raise ChunkRejected("too_large", f"policy {key[0]} env {key[1]} would have {steps} steps, over "
                                f"max_trajectory_steps {self.limits.max_trajectory_steps}")  # fmt: skip
        if not part.pieces and not last_chunk and len(self.partial) >= self.limits.max_open_trajectories:
            raise ChunkRejected("too_large", f"{len(self.partial)} trajectories in progress, the most this observer "
                                f"holds (max_open_trajectories)")  # fmt: skip
        if part.pieces and not _same_norm(part.pieces[0], piece):
            raise ChunkRejected("inconsistent_norm", f"chunk {chunk_index} of policy {key[0]} env {key[1]} carries "
                                "other normalisation statistics than its first chunk")  # fmt: skip
        if on_accept is not None:
            try:
                on_accept()
            except OSError as e:  # a full or read-only disk: the chunk is not taken, the node goes on
                raise ChunkRejected("store_failed", f"chunk {chunk_index} of policy {key[0]} not stored ({e})") from e
        # Accepted from here on.
        self.run_id = self.run_id or run_id
        self.dims = dims
        part.pieces.append(piece)
        if not last_chunk:
            self.partial[key] = part
            return None
        self.partial.pop(key, None)
        whole = Trajectory.concatenate(part.pieces)
        self.complete[key] = whole
        if self.keep > 0:
            old = sorted({p for p, _ in self.complete})[: -self.keep]
            for k in [k for k in self.complete if k[0] in old]:
                del self.complete[k]
                self.evicted.add(k)
        return whole

    def complete_policies(self) -> list[int]:
        """Every complete policy, in memory or (with ``keep``) let go."""
        return sorted({p for p, _ in self.complete} | {p for p, _ in self.evicted})

    def partial_policies(self) -> list[int]:
        return sorted({p for p, _ in self.partial})

    def buffered_steps(self) -> int:
        return sum(t.num_steps for t in self.complete.values()) + sum(
            p.num_steps for part in self.partial.values() for p in part.pieces
        )

    def trajectories(self, window: int = 0) -> list[Trajectory]:
        """Complete trajectories of the last ``window`` policies (0 = all), in policy order; a
        policy observed on several envs contributes their concatenation."""
        policies = sorted({p for p, _ in self.complete})
        if window > 0:
            policies = policies[-window:]
        return [
            Trajectory.concatenate([self.complete[k] for k in sorted(self.complete) if k[0] == p]) for p in policies
        ]


def _same_norm(a: Trajectory, b: Trajectory) -> bool:
    """One policy's chunks are cut from one trajectory and carry its statistics to the bit."""
    same = np.array_equal(a.obs_mean, b.obs_mean) and np.array_equal(a.obs_var, b.obs_var)
    return same and a.obs_count == b.obs_count
