"""The observer's trained policy on disk: DIR/policy.safetensors (a ppo.GaussianActor state dict)
and DIR/policy.json (the normalisation it acts on, its settings and scores, the sha256 of the
weights and one of the JSON itself). Read back only after both verify."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.core.checkpoint import (
    CheckpointError,
    atomic_write,
    decode_tensors,
    encode_tensors,
    header_digest,
    sha256,
)
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy import GaussianActor
from lfl_nodes.core.provenance import git_commit

WEIGHTS, META = "policy.safetensors", "policy.json"


def write_policy(directory: str | Path, actor: dict, stats: RunningMeanStd, hidden: int, **meta) -> Path:
    """Write the weights, then the JSON that vouches for them (each atomically): a reader between
    the two sees the older JSON, whose sha256 refuses the newer weights. Returns the JSON's path."""
    d = Path(directory)
    data = encode_tensors({k: np.asarray(torch.as_tensor(v).detach().cpu()) for k, v in actor.items()})
    body = {**meta, "hidden": hidden, "obs_mean": np.asarray(stats.mean).tolist(),
            "obs_var": np.asarray(stats.var).tolist(), "obs_count": float(stats.count), "sha256": sha256(data),
            "commit": meta.get("commit", git_commit())}  # fmt: skip
    body["header_sha256"] = header_digest(body)
    atomic_write(d / WEIGHTS, data)
    atomic_write(d / META, json.dumps(body, indent=1).encode())
    return d / META


def read_policy(directory: str | Path) -> tuple[dict[str, torch.Tensor], RunningMeanStd, dict]:
    """(GaussianActor state dict, the statistics it acts on, the JSON) of a written policy, every
    part checked; CheckpointError names the file and the problem."""
    d = Path(directory)
    meta_path, weights_path = d / META, d / WEIGHTS
    try:
        meta = json.loads(meta_path.read_bytes())
    except OSError as e:
        raise CheckpointError(f"{meta_path}: cannot read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{meta_path}: not JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("header_sha256"), str):
        raise CheckpointError(f"{meta_path}: not a policy file (no header_sha256)")
    if header_digest(meta) != meta["header_sha256"]:
        raise CheckpointError(f"{meta_path}: header_sha256 mismatch (the JSON was changed or damaged)")
    try:
        data = weights_path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{weights_path}: cannot read ({e.strerror or e})") from None
    tensors = decode_tensors(data, str(meta.get("sha256", "")), str(weights_path))
    hidden = meta.get("hidden")
    try:
        mean, var = (np.asarray(meta[k], np.float64) for k in ("obs_mean", "obs_var"))
        count = float(meta["obs_count"])
        obs_dim, act_dim = tensors["mean.0.weight"].shape[1], tensors["log_std"].shape[0]
        if not isinstance(hidden, int) or mean.shape != (obs_dim,) or var.shape != (obs_dim,):
            raise ValueError(f"hidden {hidden!r}, statistics of {mean.shape} / {var.shape} for {obs_dim} obs dims")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all() and math.isfinite(count)):
            raise ValueError("statistics that are not finite (or a negative variance)")
        actor = {k: torch.as_tensor(v) for k, v in tensors.items()}
        with torch.random.fork_rng(devices=[]):  # the check draws an initialisation: leave the caller's RNG
            GaussianActor(obs_dim, act_dim, hidden).load_state_dict(actor)
        if not all(torch.isfinite(v).all() for v in actor.values()):
            raise ValueError("weights that are not finite")
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{d}: not a GaussianActor policy ({type(e).__name__}: {e})") from None
    return actor, RunningMeanStd.of(mean, var, count), meta
