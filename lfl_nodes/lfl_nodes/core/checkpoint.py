"""Reward-model checkpoints: safetensors bytes (no pickle, ever) plus a JSON header and a sha256.

The same bytes travel in RewardModel.weights and sit on disk as ``reward_vNNNN.safetensors``,
beside ``reward_vNNNN.json`` (the header, including the sha256). Files are written atomically
(temp file + rename), so a reader never sees half a checkpoint.
"""

from __future__ import annotations

import hashlib
import itertools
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
from lfl_nodes.core.trajectory import UINT32_MAX  # also the bound of RewardModel's version and policy_indices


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


def decode_tensors(data: bytes, expected_sha256: str, what: str, *, finite: bool = False) -> dict[str, np.ndarray]:
    """Verify the checksum, then parse. Raises CheckpointError naming ``what``. ``finite``: also
    refuse a float tensor holding NaN or inf (a reward model's never does; a diverged fit's would)."""
    if not data:
        raise CheckpointError(f"{what}: no weights")
    digest = sha256(data)
    if digest != expected_sha256:
        raise ChecksumMismatch(f"{what}: sha256 mismatch (got {digest[:12]}..., header says {expected_sha256[:12]}...)")
    try:  # numpy has no BF16 / F8 dtypes: for them the loader raises KeyError
        tensors = st_load(bytes(data))
    except (SafetensorError, ValueError, KeyError, TypeError, OverflowError) as e:
        raise CheckpointError(f"{what}: not a valid safetensors payload ({type(e).__name__}: {e})") from e
    for name, t in tensors.items() if finite else ():
        if t.dtype.kind in "fc" and not np.isfinite(t).all():
            raise CheckpointError(f"{what}: tensor {name} is not finite")
    return tensors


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
    if checkpoint_files(directory / f"{stem}.json"):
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


def _finite(v) -> bool:
    """A JSON number that a float holds, finite (an int past 1e308 is not)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _parse_header(path: Path, fields) -> RewardHeader:
    if not isinstance(fields, dict):
        raise CheckpointError(f"{path}: header is not a JSON object")
    expected = fields.pop("header_sha256", None)
    if expected is None:
        raise CheckpointError(f"{path}: header has no header_sha256 (written by an older lfl, or edited)")
    if header_digest(fields) != expected:
        raise CheckpointError(f"{path}: header sha256 mismatch (the JSON was changed after it was written)")
    return _check_fields(path, fields)


def _check_fields(path, fields: dict) -> RewardHeader:
    """The header's fields, checked one by one (the digest proves them unchanged, not sane)."""
    required = {"run_id", "env_id", "version", "policy_indices", "architecture"}  # RewardHeader has no default
    unknown, missing = set(fields) - set(_HEADER_TYPES), required - set(fields)
    if unknown or missing:
        raise CheckpointError(f"{path}: header fields unknown {sorted(unknown)} / missing {sorted(missing)}")
    for name, kind in _HEADER_TYPES.items():
        if name in fields and (not isinstance(fields[name], kind) or isinstance(fields[name], bool)):
            raise CheckpointError(f"{path}: header field {name} has type {type(fields[name]).__name__}")
    if not 1 <= fields["version"] <= UINT32_MAX:
        raise CheckpointError(f"{path}: header version must be in [1, {UINT32_MAX}], got {fields['version']}")
    indices = fields["policy_indices"]
    ints = all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= UINT32_MAX for k in indices)
    if len(indices) < 2 or not ints or any(b <= a for a, b in itertools.pairwise(indices)):  # as a fit makes them
        raise CheckpointError(f"{path}: header policy_indices must be 2 or more integers in [0, {UINT32_MAX}], "
                              f"strictly increasing (got {indices[:8]})")  # fmt: skip
    mean, var = fields.get("obs_mean", []), fields.get("obs_var", [])
    numbers = all(_finite(v) for v in mean + var)
    if len(mean) != len(var) or not numbers or any(v < 0 for v in var):
        raise CheckpointError(f"{path}: header obs_mean / obs_var must be finite numbers of one length, obs_var >= 0")
    count = fields.get("obs_count", 0.0)
    if not _finite(count) or count < 0:
        raise CheckpointError(f"{path}: header obs_count must be finite and >= 0, got {count}")
    # NaN is a loss not measured (T-REX with no held-out pairs); inf is a diverged fit.
    losses = fields.get("losses", {})
    bad = [k for k, v in losses.items() if not _finite(v) and not (isinstance(v, float) and math.isnan(v))]
    if bad:
        raise CheckpointError(f"{path}: header losses {bad[:4]} must be numbers, not infinite")
    return RewardHeader(**fields)


def check_reward_model(header: RewardHeader, weights: bytes, policy: bytes = b"", what: str = "reward model") -> None:
    """Raise CheckpointError unless a freshly fitted model is one load_checkpoint would take back:
    its header as JSON passes the header checks, its tensors are finite. Run before saving it."""
    try:
        fields = json.loads(json.dumps(asdict(header)))
    except (TypeError, ValueError) as e:  # a numpy scalar in the losses, ...
        raise CheckpointError(f"{what}: header is not JSON ({e})") from e
    _check_fields(what, fields)
    decode_tensors(weights, sha256(weights), what, finite=True)
    if policy:
        decode_tensors(policy, sha256(policy), f"{what} policy", finite=True)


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
    decode_tensors(data, sha256, str(path), finite=True)
    return data


# Versions are written with at least 4 digits: reward_v0007, reward_v10000.
_HEADER_NAME = re.compile(r"reward_v(\d{4,})\.json")


def checkpoint_headers(directory: Path) -> list[Path]:
    """Every reward_vNNNN.json in ``directory``, oldest version first (by number: v10000 after v9999)."""
    named = [
        (int(m.group(1)), p) for p in Path(directory).glob("reward_v*.json") if (m := _HEADER_NAME.fullmatch(p.name))
    ]
    return [p for _, p in sorted(named)]


def latest_checkpoint(directory: Path) -> Path | None:
    headers = checkpoint_headers(directory)
    return headers[-1] if headers else None


def checkpoint_files(header_path: Path) -> list[Path]:
    """The files of the checkpoint a header names that exist (not a glob: reward_v1000* would take reward_v10000's)."""
    stem = Path(header_path).with_suffix("")
    names = (".json", ".safetensors", "_policy.safetensors")
    return [p for p in (stem.with_name(stem.name + n) for n in names) if p.exists() or p.is_symlink()]


def highest_version(directory: Path) -> int:
    """The highest version any file in ``directory`` is named for, readable or not: a new
    checkpoint takes the next one, so a corrupt file never has its number reused."""

    # Quarantined files keep the number inside their name (checkpoints_reward_v0003.json).
    versions = [
        int(m.group(1)) for p in Path(directory).glob("*reward_v*") if (m := re.search(r"reward_v(\d{4,})", p.name))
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
