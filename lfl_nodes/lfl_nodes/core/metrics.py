"""Per-run metrics as CSV: one row of scalars per event (a PPO update, an Algorithm 1 fit), flushed
as written so that a run cut short keeps what it measured. CSV, not TensorBoard event files: it
needs no extra dependency and every plotting tool reads it. Also the ETA that progress lines give."""

from __future__ import annotations

import csv
import math
from pathlib import Path


def flatten(prefix: str, values: dict) -> dict:
    """{"a": 1, "b": {"c": 2}} -> {"prefix_a": 1, "prefix_b_c": 2}."""
    out = {}
    for k, v in values.items():
        key = f"{prefix}_{k}" if prefix else str(k)
        out.update(flatten(key, v) if isinstance(v, dict) else {key: v})
    return out


def ppo_row(u, **extra) -> dict:
    """The row of one PPO update (a ppo.UpdateResult): its number (1-based), env steps and rate,
    ``extra``, then its losses (loss_policy_loss, loss_value_loss, loss_approx_kl,
    loss_clip_fraction, loss_entropy) and seconds by phase (seconds_env, ...)."""
    return {"update": u.policy_index + 1, "env_steps": u.env_steps, "steps_per_second": u.steps_per_second,
            **extra, "loss": u.losses, "seconds": u.timings}  # fmt: skip


def eta_s(done: int, total: int, elapsed: float) -> float:
    """Seconds left of ``total`` steps at the mean pace of the ``done`` so far (nan before the first)."""
    return (total - done) * elapsed / done if done > 0 else math.nan


class MetricsLog:
    """Append rows to ``path`` (None: do nothing). The first row's keys are the columns; a later
    key outside them is dropped, a missing one left empty."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self._file = None
        self._writer: csv.DictWriter | None = None

    def write(self, **row) -> None:
        if self.path is None:
            return
        row = {k: (f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else v) for k, v in flatten("", row).items()}
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._file = open(self.path, "a", newline="")  # noqa: SIM115 (kept open for the run)
            self._writer = csv.DictWriter(self._file, fieldnames=list(row), extrasaction="ignore", restval="")
            if new:
                self._writer.writeheader()
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file, self._writer = None, None
