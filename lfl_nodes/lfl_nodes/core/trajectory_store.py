"""On-disk store of accepted chunks, so a restarted observer loses none of them.

One safetensors file per chunk: <dir>/<run_id>/p<policy>_e<env>_c<chunk>.safetensors with the
arrays as tensors and the message metadata as safetensors metadata; written atomically.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
from safetensors import SafetensorError, safe_open

from lfl_nodes.core.checkpoint import CheckpointError, atomic_write, encode_tensors
from lfl_nodes.core.trajectory import Trajectory, TrajectoryError, check_run_id

_ARRAYS = ("observations", "next_observations", "actions", "terminated", "truncated", "obs_mean", "obs_var")
_NAME = re.compile(r"^p(\d+)_e(\d+)_c(\d+)\.safetensors$")


def _safe_run(run_id: str) -> str:
    try:
        return check_run_id(run_id)
    except TrajectoryError as e:
        raise ValueError(str(e)) from None


def save_chunk(directory: Path, run_id: str, chunk_index: int, last_chunk: bool, piece: Trajectory) -> Path:
    tensors = {name: np.asarray(getattr(piece, name)) for name in _ARRAYS}
    tensors["terminated"] = tensors["terminated"].astype(np.uint8)
    tensors["truncated"] = tensors["truncated"].astype(np.uint8)
    meta = {"run_id": run_id, "chunk_index": chunk_index, "last_chunk": last_chunk,
            "policy_index": piece.policy_index, "env_index": piece.env_index, "num_states": piece.num_states,
            "num_actions": piece.num_actions, "obs_count": piece.obs_count, "obs_dim": piece.obs_dim,
            "act_dim": piece.act_dim}  # fmt: skip
    meta_json = json.dumps(meta)
    data = encode_tensors(tensors, metadata={"lfl": meta_json, "sha256": _digest(tensors, meta_json)})
    path = (
        Path(directory)
        / _safe_run(run_id)
        / f"p{piece.policy_index:06d}_e{piece.env_index:03d}_c{chunk_index:05d}.safetensors"
    )
    atomic_write(path, data, "store_chunk")
    return path


def _digest(tensors: dict[str, np.ndarray], meta_json: str) -> str:
    """sha256 over the metadata and every array (name, dtype, shape, bytes): a stored chunk's
    checksum covers its data and its header."""
    h = hashlib.sha256(meta_json.encode())
    for name in _ARRAYS:
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


_META_TYPES = {"run_id": str, "chunk_index": int, "last_chunk": bool, "policy_index": int, "env_index": int,
               "num_states": int, "num_actions": int, "obs_count": (int, float), "obs_dim": int,
               "act_dim": int}  # fmt: skip


def load_chunk(path: Path) -> tuple[str, int, bool, Trajectory]:
    """(run_id, chunk_index, last_chunk, piece), verified (checksum) and validated as a chunk from
    the network is. Raises CheckpointError naming the file and the problem."""
    try:
        with safe_open(str(path), framework="numpy") as f:
            metadata = f.metadata() or {}
            meta_json = metadata["lfl"]
            t = {name: f.get_tensor(name) for name in _ARRAYS}
        meta = json.loads(meta_json)
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError, TypeError) as e:
        raise CheckpointError(f"{path}: unreadable stored chunk ({type(e).__name__}: {e})") from e
    if "sha256" not in metadata:
        raise CheckpointError(f"{path}: stored chunk has no checksum")
    if _digest(t, meta_json) != metadata["sha256"]:
        raise CheckpointError(f"{path}: stored chunk sha256 mismatch (changed after it was written)")
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: stored chunk metadata is not a JSON object")
    bad = [k for k, kind in _META_TYPES.items() if not isinstance(meta.get(k), kind)
           or (kind is int and isinstance(meta.get(k), bool))]  # fmt: skip
    if bad:
        raise CheckpointError(f"{path}: stored chunk metadata missing or mistyped: {bad}")
    # Chunks are found (and replaced) by their name: the metadata must say the same, so no index
    # is negative and no run is another directory's.
    m = _NAME.match(Path(path).name)
    named = dict(zip(("policy_index", "env_index", "chunk_index"), map(int, m.groups()), strict=True)) if m else {}
    named["run_id"] = Path(path).parent.name
    wrong = [f"{k} {meta[k]!r}" for k in named.keys() | {"policy_index", "env_index", "chunk_index"}
             if meta[k] != named.get(k)]  # fmt: skip
    if wrong:
        raise CheckpointError(f"{path}: stored chunk metadata disagrees with its file name: {', '.join(sorted(wrong))}")
    d, a = meta["obs_dim"], meta["act_dim"]
    try:
        piece = Trajectory(
            t["observations"].reshape(-1, d), t["next_observations"].reshape(-1, d), t["actions"].reshape(-1, a),
            t["terminated"].astype(bool), t["truncated"].astype(bool), meta["policy_index"], meta["env_index"],
            meta["num_states"], meta["num_actions"], t["obs_mean"], t["obs_var"], meta["obs_count"],
        ).validate()  # fmt: skip
        check_run_id(meta["run_id"])
    except (ValueError, TrajectoryError) as e:
        raise CheckpointError(f"{path}: stored chunk is not a valid chunk ({e})") from e
    return meta["run_id"], meta["chunk_index"], meta["last_chunk"], piece


def stored_runs(directory: Path) -> list[str]:
    """Run ids with stored chunks, most recently written last."""
    runs = [p for p in Path(directory).glob("*") if p.is_dir() and any(p.glob("*.safetensors"))]
    runs.sort(key=lambda p: max(f.stat().st_mtime for f in p.glob("*.safetensors")))
    return [p.name for p in runs]


def stored_chunks(directory: Path, run_id: str) -> list[Path]:
    """A run's chunk files in (policy, env, chunk) order."""
    files = [p for p in (Path(directory) / _safe_run(run_id)).glob("*.safetensors") if _NAME.match(p.name)]
    return sorted(files, key=lambda p: tuple(int(x) for x in _NAME.match(p.name).groups()))
