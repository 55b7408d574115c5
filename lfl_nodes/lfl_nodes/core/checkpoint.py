"""Reward-model checkpoints: safetensors bytes (no pickle, ever) plus a JSON header and a sha256.

The same bytes travel in RewardModel.weights and sit on disk as ``reward_vNNNN.safetensors``,
beside ``reward_vNNNN.json`` (the header, including the sha256). Files are written atomically
(temp file + rename), so a reader never sees half a checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from lfl_nodes.core.faults import kill_point
from lfl_nodes.core.normalization import RunningMeanStd


class CheckpointError(ValueError):
    """A checkpoint (file or message) is corrupt or inconsistent; the message names it."""


class ChecksumMismatch(CheckpointError):
    """Bytes whose sha256 is not the one their header gives (changed, truncated, or another payload's)."""


@dataclass
class RewardHeader:
    """Everything about a reward model except its tensors (= RewardModel minus the bytes)."""

    run_id: str
    env_id: str
    version: int
    policy_indices: list[int]
    architecture: dict  # kind, dims, alpha_m, gamma, ...
    losses: dict[str, float] = field(default_factory=dict)
    obs_mean: list[float] = field(default_factory=list)
    obs_var: list[float] = field(default_factory=list)
    obs_count: float = 0.0
    sha256: str = ""
    policy_architecture: dict = field(default_factory=dict)
    policy_sha256: str = ""
    commit: str = ""  # the code that fitted it (core.provenance.git_commit; "" = not recorded)

    @property
    def norm(self) -> RunningMeanStd:
        """The statistics the reward model and the cloned policy act on."""
        return RunningMeanStd.of(self.obs_mean, self.obs_var, self.obs_count)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def encode_tensors(tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    return st_save({k: np.ascontiguousarray(v) for k, v in tensors.items()}, metadata=metadata)


def decode_tensors(data: bytes, expected_sha256: str, what: str) -> dict[str, np.ndarray]:
    """Verify the checksum, then parse. Raises CheckpointError naming ``what``."""
    if not data:
        raise CheckpointError(f"{what}: no weights")
    digest = sha256(data)
    if digest != expected_sha256:
        raise ChecksumMismatch(f"{what}: sha256 mismatch (got {digest[:12]}..., header says {expected_sha256[:12]}...)")
    try:
        return st_load(bytes(data))
    except (SafetensorError, ValueError) as e:
        raise CheckpointError(f"{what}: not a valid safetensors payload ({e})") from e


def atomic_write(path: Path, data: bytes, crash_point: str = "") -> None:
    """Write to a temporary name, fsync, rename into place: a reader sees the whole file or none.
    ``crash_point``: the failpoint (core/faults.py) between the write and the rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if crash_point:
            kill_point(crash_point)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def header_digest(fields: dict) -> str:
    """sha256 of a header's fields (all but header_sha256 itself), canonical JSON."""
    body = {k: v for k, v in fields.items() if k != "header_sha256"}
    return sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def save_checkpoint(directory: Path, header: RewardHeader, weights: bytes, policy: bytes = b"") -> Path:
    """Write reward_vNNNN.safetensors (+ _policy) then the JSON header last: a header on disk
    means its payloads are complete. The header carries its own sha256 (header_sha256) beside the
    payloads'. An existing version is never overwritten (CheckpointError)."""
    directory = Path(directory)
    stem = f"reward_v{header.version:04d}"
    if any(directory.glob(f"{stem}*")):
        raise CheckpointError(f"{directory / stem}.*: version {header.version} exists; a checkpoint is never "
                              "overwritten")  # fmt: skip
    header.sha256 = sha256(weights)
    atomic_write(directory / f"{stem}.safetensors", weights)
    if policy:
        header.policy_sha256 = sha256(policy)
        atomic_write(directory / f"{stem}_policy.safetensors", policy)
    path = directory / f"{stem}.json"
    fields = asdict(header)
    atomic_write(path, json.dumps({**fields, "header_sha256": header_digest(fields)}, indent=1).encode(), "checkpoint")
    return path


# The JSON types of a header's fields: a header that parses is still checked field by field.
_HEADER_TYPES = {"run_id": str, "env_id": str, "version": int, "policy_indices": list, "architecture": dict,
                 "losses": dict, "obs_mean": list, "obs_var": list, "obs_count": (int, float), "sha256": str,
                 "policy_architecture": dict, "policy_sha256": str, "commit": str}  # fmt: skip


def _parse_header(path: Path, fields) -> RewardHeader:
    if not isinstance(fields, dict):
        raise CheckpointError(f"{path}: header is not a JSON object")
    expected = fields.pop("header_sha256", None)
    if expected is None:
        raise CheckpointError(f"{path}: header has no header_sha256 (written by an older lfl, or edited)")
    if header_digest(fields) != expected:
        raise CheckpointError(f"{path}: header sha256 mismatch (the JSON was changed after it was written)")
    unknown, missing = set(fields) - set(_HEADER_TYPES), {"run_id", "env_id", "version"} - set(fields)
    if unknown or missing:
        raise CheckpointError(f"{path}: header fields unknown {sorted(unknown)} / missing {sorted(missing)}")
    for name, kind in _HEADER_TYPES.items():
        if name in fields and (not isinstance(fields[name], kind) or isinstance(fields[name], bool)):
            raise CheckpointError(f"{path}: header field {name} has type {type(fields[name]).__name__}")
    if fields["version"] < 1 or not all(isinstance(k, int) and not isinstance(k, bool)
                                        for k in fields.get("policy_indices", [])):  # fmt: skip
        raise CheckpointError(f"{path}: header version must be >= 1 and policy_indices integers")
    mean, var = fields.get("obs_mean", []), fields.get("obs_var", [])
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in mean + var)
    if len(mean) != len(var) or not numbers or any(v < 0 for v in var):
        raise CheckpointError(f"{path}: header obs_mean / obs_var must be finite numbers of one length, obs_var >= 0")
    return RewardHeader(**fields)


def load_checkpoint(header_path: Path) -> tuple[RewardHeader, bytes, bytes]:
    """Read and verify one checkpoint. Raises CheckpointError naming the file and the problem."""
    header_path = Path(header_path)
    try:
        header = _parse_header(header_path, json.loads(header_path.read_text()))
    except FileNotFoundError:
        raise CheckpointError(f"{header_path}: missing") from None
    except (ValueError, RecursionError) as e:  # not JSON, not UTF-8, or nested too deep to parse
        raise CheckpointError(f"{header_path}: unreadable header ({type(e).__name__}: {e})") from e
    except OSError as e:  # a directory in its place, no permission
        raise CheckpointError(f"{header_path}: cannot be read ({e})") from e
    weights = _read_tensors(header_path.with_suffix(".safetensors"), header.sha256, header_path)
    policy = b""
    if header.policy_sha256:
        policy_path = header_path.with_name(header_path.stem + "_policy.safetensors")
        policy = _read_tensors(policy_path, header.policy_sha256, header_path)
    return header, weights, policy


def _read_tensors(path: Path, sha256: str, header_path: Path) -> bytes:
    """The safetensors file a header names, checked against the header's sha256."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (header {header_path.name} names it)") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot be read ({e})") from e
    decode_tensors(data, sha256, str(path))
    return data


def checkpoint_headers(directory: Path) -> list[Path]:
    """Every reward_vNNNN.json in ``directory``, oldest version first."""
    return sorted(Path(directory).glob("reward_v[0-9][0-9][0-9][0-9].json"))


def latest_checkpoint(directory: Path) -> Path | None:
    headers = checkpoint_headers(directory)
    return headers[-1] if headers else None


def highest_version(directory: Path) -> int:
    """The highest version any file in ``directory`` is named for, readable or not: a new
    checkpoint takes the next one, so a corrupt file never has its number reused."""

    # Quarantined files keep the number inside their name (checkpoints_reward_v0003.json).
    versions = [
        int(m.group(1)) for p in Path(directory).glob("*reward_v*") if (m := re.search(r"reward_v(\d{4})", p.name))
    ]
    return max(versions, default=0)


def check_writable_dir(path: str | Path, name: str = "output_dir") -> None:
    """Raise ValueError (one line, naming ``name``) unless ``path`` is a directory, or can be made
    one, that this process can create and remove a file in. The probe leaves nothing behind: the
    directories it made are removed again (the node makes them when it writes)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{name} {path} exists and is not a directory")
    made: list[Path] = []
    try:
        for d in [*reversed(p.parents), p]:
            if not d.is_dir():
                d.mkdir()
                made.append(d)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".write_probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{name} {path} is not writable ({type(e).__name__}: {e.strerror or e})") from None
    finally:
        for d in reversed(made):
            try:
                d.rmdir()
            except OSError:
                pass
