"""bag_import / bag_export: a learner's trajectories as plain arrays (one .npz per policy and env)
to an lfl bag and back, so logs from any learner become datasets for bag_observer and replay.

Schema of ``p<policy>_e<env>.npz`` (what bag_export writes and bag_import reads):
  observations, next_observations  float32 (T, obs_dim)  raw (unnormalised), s' the true next state
  actions                          float32 (T, act_dim)  as sampled by the policy (before clipping)
  terminated, truncated            bool (T,)             episode ends (terminal vs time limit)
  policy_index, env_index          int64 ()              the update that produced the steps; its env
  obs_mean, obs_var                float64 (obs_dim,) or (0,)  the learner's normalisation, if any
  obs_count                        float64 ()
  num_states, num_actions          int64 ()              0 for continuous spaces
The round trip (export, import, export) is bit-identical.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import WriterError

from lfl_nodes.core.buffer import ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.trajectory import Trajectory, TrajectoryError, check_run_id
from lfl_nodes.nodes.bag_io import BagError, BagWriter, built_atomically, decoded_messages
from lfl_nodes.nodes.common import TRAJECTORY_TOPIC, apply_network_rule
from lfl_nodes.nodes.conversions import chunk_to_trajectory, trajectory_to_chunks

ARRAYS = ("observations", "next_observations", "actions", "terminated", "truncated", "obs_mean", "obs_var")
SCALARS = ("policy_index", "env_index", "obs_count", "num_states", "num_actions")


def export_bag(bag: str | Path, out: str | Path, run_id: str = "") -> list[Path]:
    """Every complete (policy, env) trajectory of one run in ``bag`` -> out/p<policy>_e<env>.npz."""
    buffer = TrajectoryBuffer(run_id)
    for _, msg in decoded_messages(bag, [TRAJECTORY_TOPIC]):  # a message that does not decode refuses the bag
        try:
            buffer.add(msg.run_id, int(msg.chunk_index), bool(msg.last_chunk), chunk_to_trajectory(msg))
        except (TrajectoryError, ChunkRejected) as e:
            print(f"dropped chunk: {e}", file=sys.stderr)
    if not buffer.complete:
        raise BagError(bag, "no complete trajectory to export")
    out = Path(out)
    if out.exists():
        raise BagError(out, "output directory exists")
    with built_atomically(out, ".bag_export.") as tmp:
        tmp.mkdir()
        for (k, e), t in sorted(buffer.complete.items()):
            arrays = {name: np.asarray(getattr(t, name)) for name in ARRAYS}
            arrays["terminated"], arrays["truncated"] = (arrays[n].astype(bool) for n in ("terminated", "truncated"))
            scalars = {name: np.asarray(getattr(t, name)) for name in SCALARS}
            np.savez(tmp / f"p{k:06d}_e{e:03d}.npz", **arrays, **scalars)
    return sorted(out.glob("*.npz"))


def _scalar(path: Path, z, name: str, default, integer: bool):
    """A 0-d schema scalar as int or float; BagError naming the file and the field otherwise."""
    if name not in z.files:
        return default
    v = z[name]
    if v.shape != ():
        raise BagError(path, f"{name} must be a scalar, got shape {v.shape}")
    if v.dtype.kind not in ("iu" if integer else "iuf"):  # no bool, complex, string
        raise BagError(path, f"{name} must be {'an integer' if integer else 'a number'}, got dtype {v.dtype}")
    return int(v) if integer else float(v)


def load_npz(path: Path) -> Trajectory:
    """One schema file as a validated Trajectory; BagError naming the file otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:  # never unpickle a file from elsewhere
            missing = [n for n in ARRAYS[:5] + ("policy_index",) if n not in z.files]
            if missing:
                raise BagError(path, f"missing arrays {missing} (see bag_import --help for the schema)")
            get = lambda n, d: z[n] if n in z.files else d  # noqa: E731
            num = lambda n: _scalar(path, z, n, 0, integer=True)  # noqa: E731
            t = Trajectory(z["observations"].astype(np.float32), z["next_observations"].astype(np.float32),
                           z["actions"].astype(np.float32), z["terminated"].astype(bool), z["truncated"].astype(bool),
                           num("policy_index"), num("env_index"), num("num_states"), num("num_actions"),
                           get("obs_mean", np.zeros(0)).astype(np.float64),
                           get("obs_var", np.zeros(0)).astype(np.float64),
                           _scalar(path, z, "obs_count", 0.0, integer=False))  # fmt: skip
        return t.validate()
    # A truncated or damaged zip raises BadZipFile, EOFError or zlib.error, and only when read.
    except (OSError, EOFError, ValueError, TypeError, zipfile.BadZipFile, zlib.error) as e:
        raise BagError(path, f"not a trajectory file ({type(e).__name__}: {e})") from None


def import_arrays(src: str | Path, bag: str | Path, run_id: str, chunk_steps: int = 2048,
                  storage: str = "mcap") -> int:  # fmt: skip
    """Every .npz in ``src`` (policy order) -> a new bag of TrajectoryChunks; returns the chunk count.
    Every file is read and validated before the bag is opened, and the bag is built beside ``bag``
    and moved there only once complete: a failure leaves nothing at ``bag``."""
    check_run_id(run_id)
    if Path(bag).exists():  # a move onto an existing directory would land inside it
        raise BagError(bag, "output exists")
    files = sorted(Path(src).glob("*.npz"))
    if not files:
        raise BagError(src, "no .npz files")
    loaded = {}
    for f in files:
        t = load_npz(f)
        key = (t.policy_index, t.env_index)
        if key in loaded:  # two files for one trajectory would make two interleaved chunk sequences
            raise BagError(f, f"policy {key[0]} env {key[1]} is also in {loaded[key][0].name}")
        loaded[key] = (f, t)
    n = 0
    try:
        with built_atomically(bag, ".bag_import.") as tmp, BagWriter(tmp, storage) as w:
            for _, (_, t) in sorted(loaded.items()):
                for m in trajectory_to_chunks(t, run_id, chunk_steps):
                    w.write(TRAJECTORY_TOPIC, n, serialize_message(m))
                    n += 1
    except BagError as e:  # it names the temporary directory: name the bag asked for
        raise BagError(bag, e.problem) from None
    except (OSError, WriterError) as e:  # e.g. a full disk
        raise BagError(bag, f"cannot write the bag ({type(e).__name__}: {e})") from None
    return n


def export_main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    ap = argparse.ArgumentParser(
        prog="bag_export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bag", help="the lfl bag to export")
    ap.add_argument("--out", required=True, help="output directory (must not exist)")
    ap.add_argument("--run-id", default="", help="the run to export (default: the bag's first)")
    ns = ap.parse_args(args)
    try:
        files = export_bag(ns.bag, ns.out, ns.run_id)
    except BagError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"exported {len(files)} trajectories to {ns.out}")


def import_main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    ap = argparse.ArgumentParser(
        prog="bag_import", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("arrays", help="directory of p<policy>_e<env>.npz files")
    ap.add_argument("--out", required=True, help="the bag directory to write (must not exist)")
    ap.add_argument("--run-id", required=True, help="the run id the chunks carry")
    ap.add_argument(
        "--chunk-steps", type=int, default=2048, help="steps per TrajectoryChunk message (as the learner's chunk_steps)"
    )
    ap.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="the bag's storage format")
    ns = ap.parse_args(args)
    try:
        if ns.chunk_steps < 1:
            raise ValueError(f"--chunk-steps must be >= 1, got {ns.chunk_steps}")
        n = import_arrays(ns.arrays, ns.out, ns.run_id, ns.chunk_steps, ns.storage)
    except (BagError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2 if isinstance(e, ValueError) and not isinstance(e, TrajectoryError) else 1) from None
    print(f"wrote {n} chunks to {ns.out}")
