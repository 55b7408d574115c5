"""The observer's trained policy on disk: DIR/policy.json (the normalisation it acts on, its
settings and scores, the name and sha256 of its weights file and a sha256 of the JSON itself) and
DIR/policy_<sha12>.safetensors (a ppo.GaussianActor state dict). Read back only after both verify.
The weights are named by their hash and the JSON is replaced last, so a writer killed at any point
leaves the previous pair readable."""

from __future__ import annotations

import json
import math
import re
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
from lfl_nodes.core.policy import load_actor
from lfl_nodes.core.provenance import git_commit

META = "policy.json"
WEIGHTS = re.compile(r"policy_[0-9a-f]{12}\.safetensors")  # the only weights name a JSON may give
MAX_HIDDEN = 4096  # an edited JSON must not size an allocation (reward_model.MAX_WIDTH's bound)


def write_policy(directory: str | Path, actor: dict, stats: RunningMeanStd, hidden: int, **meta) -> Path:
    """Write the weights under their hash's name, then the JSON that names them (each atomically),
    then remove the previous weights. ``meta`` goes into the JSON (``commit``: the code's, looked up
    if not given). Returns the JSON's path."""
    d = Path(directory)
    data = encode_tensors({k: np.asarray(torch.as_tensor(v).detach().cpu()) for k, v in actor.items()})
    digest = sha256(data)
    weights = f"policy_{digest[:12]}.safetensors"
    body = {**meta, "hidden": hidden, "obs_mean": np.asarray(stats.mean).tolist(),
            "obs_var": np.asarray(stats.var).tolist(), "obs_count": float(stats.count), "weights": weights,
            "sha256": digest, "commit": meta["commit"] if "commit" in meta else git_commit()}  # fmt: skip
    body["header_sha256"] = header_digest(body)
    atomic_write(d / weights, data)
    atomic_write(d / META, json.dumps(body, indent=1).encode())
    for old in d.glob("policy_*.safetensors"):
        if old.name != weights and WEIGHTS.fullmatch(old.name):
            old.unlink(missing_ok=True)
    return d / META


def read_policy(directory: str | Path) -> tuple[dict[str, torch.Tensor], RunningMeanStd, dict]:
    """(GaussianActor state dict, the statistics it acts on, the JSON) of a written policy, every
    part checked; CheckpointError names the file and the problem."""
    d = Path(directory)
    meta_path = d / META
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
    name = meta.get("weights")
    if not isinstance(name, str) or not WEIGHTS.fullmatch(name):
        raise CheckpointError(f"{meta_path}: weights must name a policy_<sha12>.safetensors file, got {name!r}")
    weights_path = d / name
    try:
        data = weights_path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{weights_path}: cannot read ({e.strerror or e})") from None
    tensors = decode_tensors(data, str(meta.get("sha256", "")), str(weights_path))
    hidden = meta.get("hidden")
    try:
        mean, var = (np.asarray(meta[k], np.float64) for k in ("obs_mean", "obs_var"))
        count = float(meta["obs_count"])
        (width, obs_dim), act_dim = tensors["mean.0.weight"].shape, tensors["log_std"].shape[0]
        if type(hidden) is not int or not 1 <= hidden <= MAX_HIDDEN or hidden != width:
            raise ValueError(f"hidden {hidden!r} for weights {width} wide (at most {MAX_HIDDEN})")
        if mean.shape != (obs_dim,) or var.shape != (obs_dim,):
            raise ValueError(f"statistics of {mean.shape} / {var.shape} for {obs_dim} obs dims")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all() and math.isfinite(count)):
            raise ValueError("statistics that are not finite (or a negative variance)")
        actor = {k: torch.as_tensor(v) for k, v in tensors.items()}
        load_actor(actor, obs_dim, act_dim, hidden)
        if not all(torch.isfinite(v).all() for v in actor.values()):
            raise ValueError("weights that are not finite")
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{d}: not a GaussianActor policy ({type(e).__name__}: {e})") from None
    return actor, RunningMeanStd.of(mean, var, count), meta
