"""On-disk store of accepted chunks, so a restarted observer loses none of them.

One safetensors file per chunk: <dir>/<run_id>/p<policy>_e<env>_c<chunk>.safetensors with the
arrays as tensors and the message metadata as safetensors metadata; written atomically.
"""

from __future__ import annotations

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
    data = encode_tensors(tensors, metadata={"lfl": json.dumps(meta)})
    path = (
        Path(directory)
        / _safe_run(run_id)
        / f"p{piece.policy_index:06d}_e{piece.env_index:03d}_c{chunk_index:05d}.safetensors"
    )
    atomic_write(path, data)
    return path


def load_chunk(path: Path) -> tuple[str, int, bool, Trajectory]:
    """(run_id, chunk_index, last_chunk, piece). Raises CheckpointError naming the file."""
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = json.loads(f.metadata()["lfl"])
            t = {name: f.get_tensor(name) for name in _ARRAYS}
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError, TypeError) as e:
        raise CheckpointError(f"{path}: unreadable stored chunk ({e})") from e
    d, a = meta["obs_dim"], meta["act_dim"]
    piece = Trajectory(
        t["observations"].reshape(-1, d), t["next_observations"].reshape(-1, d), t["actions"].reshape(-1, a),
        t["terminated"].astype(bool), t["truncated"].astype(bool), meta["policy_index"], meta["env_index"],
        meta["num_states"], meta["num_actions"], t["obs_mean"], t["obs_var"], meta["obs_count"],
    )  # fmt: skip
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
