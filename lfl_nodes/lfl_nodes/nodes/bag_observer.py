"""bag_observer: the observer's Algorithm 1 on a bag's trajectory chunks, with no DDS; writes the
checkpoint the live observer would have written from the same messages."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from lfl_nodes.core.algorithm1 import Algorithm1Config
from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
from lfl_nodes.core.buffer import ChunkRejected, TrajectoryBuffer
from lfl_nodes.core.checkpoint import save_checkpoint
from lfl_nodes.core.config_help import field_help
from lfl_nodes.core.reward_fitting import ALGORITHMS, fit_reward_model
from lfl_nodes.core.trajectory import ChunkLimits, TrajectoryError, check_run_id
from lfl_nodes.core.trex import TrexConfig
from lfl_nodes.core.vector_env import check_env_id, env_dims
from lfl_nodes.nodes.bag_io import BagError, built_atomically, decoded_messages
from lfl_nodes.nodes.common import LEARNER_PROGRESS_TOPIC, TRAJECTORY_TOPIC, apply_network_rule
from lfl_nodes.nodes.conversions import chunk_to_trajectory
from lfl_nodes.nodes.observer import ObserverNodeConfig
from lfl_nodes.nodes.params import params_section, typed


def offline_observer(
    bag: str,
    out: str,
    run_id: str = "",
    env_index: int = -1,
    window: int = 0,
    env_id: str = "",
    tabular: TabularAlgorithm1Config | None = None,
    neural: Algorithm1Config | None = None,
    min_policies: int = 2,
    algorithm: str = "lfl",
    trex: TrexConfig | None = None,
    limits: ChunkLimits | None = None,
) -> Path:
    """Algorithm 1 (or ``algorithm="trex_time"``: T-REX) on a bag's trajectory chunks, validated
    exactly as the live observer does.
    Writes <out>/checkpoints/reward_v0001.* and returns the header path; leaves nothing on error.
    Like the live observer, it fits only on at least max(2, min_policies) complete policies.
    ``env_id`` "": the env the bag's learner reported; one given must be that env."""
    out_dir = Path(out)
    if out_dir.exists():
        raise BagError(out, "output directory exists")
    buffer, envs = _read_bag(bag, TrajectoryBuffer(run_id, env_index, limits=limits))
    trajectories = buffer.trajectories(window)
    complete = buffer.complete_policies()
    if 0 < window < len(complete):  # said, not silent: a params file's window may be the live observer's
        left = complete[: len(complete) - window]
        print(f"warning: window {window}: fitting on the last {window} of {len(complete)} complete policies; "
              f"policies {', '.join(map(str, left))} left out (--window 0 uses all)", file=sys.stderr)  # fmt: skip
    need = max(2, min_policies)
    if len(trajectories) < need:
        dropped = ", ".join(f"{r} {n}" for r, n in sorted(buffer.rejected.items()))
        raise BagError(bag, f"needs complete trajectories of at least {need} policies, found {len(trajectories)}"
                       + (f" (chunks dropped: {dropped})" if dropped else ""))  # fmt: skip
    env_id = _bag_env(bag, buffer, envs.get(buffer.run_id, set()), env_id, discrete=bool(trajectories[0].num_states))
    header, weights, policy = fit_reward_model(trajectories, buffer.run_id, env_id, tabular, neural,
                                               algorithm=algorithm, trex=trex)  # fmt: skip
    header.version = 1
    with built_atomically(out_dir, ".bag_observer.") as tmp:
        save_checkpoint(tmp / "checkpoints", header, weights, policy)
    return out_dir / "checkpoints" / "reward_v0001.json"


def _read_bag(bag: str, buffer: TrajectoryBuffer) -> tuple[TrajectoryBuffer, dict[str, set[str]]]:
    """Every chunk of the bag into ``buffer`` (bad ones dropped with a line, as live), and the envs
    each run's learner said it ran (its lfl/learner_progress)."""
    envs: dict[str, set[str]] = {}
    # Every message of the bag is decoded, a bad one refuses the bag, before anything is written.
    for m, msg in decoded_messages(bag, [TRAJECTORY_TOPIC, LEARNER_PROGRESS_TOPIC]):
        if m.topic == LEARNER_PROGRESS_TOPIC:
            envs.setdefault(str(msg.run_id), set()).update([str(msg.env_id)] if msg.env_id else [])
            continue
        try:
            buffer.add(msg.run_id, int(msg.chunk_index), bool(msg.last_chunk), chunk_to_trajectory(msg))
        except (TrajectoryError, ChunkRejected) as e:
            print(f"dropped chunk: {e}", file=sys.stderr)
    return buffer, envs


def _bag_env(bag: str, buffer: TrajectoryBuffer, ids: set[str], env_id: str, discrete: bool) -> str:
    """The env to fit for: the one the run's learner reported (``ids``), which a given ``env_id``
    must match; checked against the chunks' dims where the env builds here."""
    if len(ids) > 1:
        raise BagError(bag, f"run {buffer.run_id!r}: learner_progress names several envs {sorted(ids)}")
    found = next(iter(ids), "")
    if env_id and found and env_id != found:
        raise BagError(bag, f"env_id {env_id!r} given, but the bag's learner ran {found!r}")
    env_id = env_id or found or ("gridworld" if discrete else "")
    if not env_id:
        raise BagError(bag, f"no env_id: the bag has no learner_progress of run {buffer.run_id!r}; pass --env-id")
    # The live observer pins its chunks' dims to its env; here the env is known only now. Not the
    # grid world's: a discrete bag is fitted at its own size (up to max_states), whoever recorded it.
    try:
        check_env_id(env_id)
        dims = env_dims(env_id) if env_id != "gridworld" else None
    except ValueError as e:
        raise BagError(bag, str(e)) from None
    except Exception:  # a registered env that does not build here: the chunks decide, as live
        dims = None
    if dims is not None and buffer.dims != dims:
        raise BagError(bag, f"run {buffer.run_id!r}: chunks of (obs, act, states, actions) {buffer.dims}, "
                       f"{env_id} has {dims}")  # fmt: skip
    return env_id


def _add_dataclass_args(ap: argparse.ArgumentParser, cls, prefix: str = "") -> None:
    """One flag per field, spelt like the ROS parameter with dashes (neural_policy_steps:
    --neural-policy-steps), its help the field's comment."""
    helps = field_help(cls)
    group = ap.add_argument_group(f"{cls.__name__} (the observer's {prefix or ''}* parameters)")
    for f in dataclasses.fields(cls):
        default = f.default
        kind = type(default) if not isinstance(default, bool) else (lambda s: s.lower() in ("1", "true", "yes"))
        group.add_argument(f"--{(prefix + f.name).replace('_', '-')}", dest=f"{prefix}{f.name}", type=kind,
                           default=default, help=f"{helps.get(f.name, '')} (default: %(default)s)")  # fmt: skip


# Observer node parameters that mean nothing offline (DDS timing, the live node's own output):
# every ObserverNodeConfig field bag_observer has no flag for, so the set follows the dataclass.
_OFFLINE = {"env_id", "run_id", "env_index", "window", "min_policies", "algorithm"}
_LIVE_ONLY = {f.name for f in dataclasses.fields(ObserverNodeConfig)} - _OFFLINE | {"use_sim_time"}


def main(args=None):
    apply_network_rule()  # no DDS here, but every process keeps discovery local
    ap = argparse.ArgumentParser(prog="bag_observer", description="Run the observer's Algorithm 1 on a bag.")
    ap.add_argument("bag", help="the recorded lfl bag (its directory or storage file)")
    ap.add_argument("--params-file", default="",
                    help="ROS 2 params file: its observer section sets the defaults (the live observer's file works); "
                         "flags override it")  # fmt: skip
    ap.add_argument("--out", required=True, help="output directory (must not exist)")
    node_help = field_help(ObserverNodeConfig)
    ap.add_argument("--run-id", default="", help=node_help["run_id"])
    ap.add_argument("--env-index", type=int, default=-1, help=node_help["env_index"])
    ap.add_argument("--window", type=int, default=0, help=node_help["window"])
    ap.add_argument("--min-policies", type=int, default=2, help=node_help["min_policies"])
    ap.add_argument("--env-id", default="",
                    help=f"{node_help['env_id']} (default: the one the bag's learner_progress names)")  # fmt: skip
    ap.add_argument("--algorithm", default="lfl", choices=ALGORITHMS, help=node_help["algorithm"])
    _add_dataclass_args(ap, TabularAlgorithm1Config)
    _add_dataclass_args(ap, Algorithm1Config, prefix="neural_")
    _add_dataclass_args(ap, TrexConfig, prefix="trex_")
    _add_dataclass_args(ap, ChunkLimits)
    argv = args if args is not None else sys.argv[1:]
    try:
        ns, tab, neu, trex, limits = _usage(ap, argv)
    except ValueError as e:  # bad usage: a params file, a value out of range; exit 2, as argparse's own
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    try:
        path = offline_observer(ns["bag"], ns["out"], ns["run_id"], ns["env_index"], ns["window"], ns["env_id"], tab,
                                neu, ns["min_policies"], ns["algorithm"], trex, limits)  # fmt: skip
    except (BagError, ValueError) as e:  # bad data: the bag, what it holds, a fit it cannot make
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"reward model written: {path}")


def _usage(ap: argparse.ArgumentParser, argv: list[str]):
    """(flags, tabular, neural, trex configs, chunk limits) from the command line and its params file; ValueError
    (one line) for a params file that cannot be used and for any value a config refuses."""
    params_file = ap.parse_known_args(argv)[0].params_file
    if params_file:
        known = {a.dest for a in ap._actions} - {"help", "bag", "out", "params_file"}
        defaults = params_section(params_file, "observer", known, ignored=_LIVE_ONLY)  # ParamsFileError
        kinds = {a.dest: type(a.default) for a in ap._actions if a.dest in defaults}
        try:
            ap.set_defaults(**{k: typed(v, kinds[k], k) for k, v in defaults.items()})
        except ValueError as e:
            raise ValueError(f"{params_file}: params file: {e}") from None
    ns = vars(ap.parse_args(argv))
    if Path(ns["out"]).exists():
        raise ValueError(f"{ns['out']}: output directory exists")
    if ns["run_id"]:
        check_run_id(ns["run_id"])
    if ns["env_id"]:
        check_env_id(ns["env_id"])
    for name, low in (("env_index", -1), ("window", 0), ("min_policies", 0)):
        if ns[name] < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {ns[name]}")
    if ns["window"] == 1:  # one policy shows no improvement, as the live observer says
        raise ValueError("--window must be 0 (all) or >= 2, got 1")
    tab = TabularAlgorithm1Config(**{f.name: ns[f.name] for f in dataclasses.fields(TabularAlgorithm1Config)})
    neu = Algorithm1Config(**{f.name: ns["neural_" + f.name] for f in dataclasses.fields(Algorithm1Config)})
    trex = TrexConfig(**{f.name: ns["trex_" + f.name] for f in dataclasses.fields(TrexConfig)})
    limits = ChunkLimits(**{f.name: ns[f.name] for f in dataclasses.fields(ChunkLimits)})
    return ns, tab, neu, trex, limits
