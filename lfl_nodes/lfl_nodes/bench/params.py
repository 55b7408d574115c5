"""The benches' settings, read from the nodes' params files (lfl_nodes/config/*.yaml) with the nodes'
own reader (nodes/params.py): a bench runs the experiment its file defines, its flags only override.
Every bench takes ``--params-file`` and ``--set NODE.PARAMETER=VALUE`` from ``add_params_args``; a
flag that mirrors a config field gets that field's help (``flag_help``)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from lfl_nodes.core.config_help import field_help

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"  # the params files shipped with lfl_nodes
NODES = ("learner", "observer", "observer_policy")  # the sections of an experiment's params file


def declared(env_id: str) -> dict[str, set[str]]:
    """The parameters each node declares for ``env_id``: a name outside them is a typo."""
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.core.gridworld_learners import GridLearnerConfig
    from lfl_nodes.core.ppo import PPOConfig
    from lfl_nodes.core.trajectory import ChunkLimits
    from lfl_nodes.core.trex import TrexConfig
    from lfl_nodes.nodes.learner import LearnerNodeConfig  # nodes import rclpy: only when asked
    from lfl_nodes.nodes.observer import ObserverNodeConfig
    from lfl_nodes.nodes.observer_policy import ObserverPolicyConfig

    names = lambda *classes, prefix="": {prefix + f.name for c in classes for f in dataclasses.fields(c)}  # noqa: E731
    backend = GridLearnerConfig if env_id == "gridworld" else PPOConfig
    return {"learner": names(LearnerNodeConfig, backend),
            "observer": names(ObserverNodeConfig, TabularAlgorithm1Config, ChunkLimits)
                        | names(Algorithm1Config, prefix="neural_")
                        | names(TrexConfig, prefix="trex_"),
            "observer_policy": names(PPOConfig, ObserverPolicyConfig)}  # fmt: skip


def parse_sets(items: list[str]) -> dict:
    """["observer.window=5", ...] -> {"observer.window": 5}, typed as in a params file."""
    from lfl_nodes.nodes.params import parse_sets as parse

    nested = parse(items, NODES)
    return {f"{node}.{k}": v for node, kv in nested.items() for k, v in kv.items()}


def read_sections(path: str | Path, overrides: dict | None = None, nodes: tuple[str, ...] = NODES) -> dict:
    """{node: {parameter: value}} of ``nodes``' sections, each name checked against what the node
    declares; ``overrides`` {"node.parameter": value} apply as if written in the file."""
    from lfl_nodes.nodes.params import ParamsFileError, params_section

    env_id = params_section(path, "learner").get("env_id", "gridworld")  # the learner node's default
    known = declared(env_id)
    sections = {node: params_section(path, node, known[node]) for node in nodes}
    for key, value in (overrides or {}).items():
        node, _, name = key.partition(".")
        if node not in sections or name not in known[node]:
            raise ParamsFileError(path, f"override {key!r}: no such parameter")
        sections[node][name] = value
    return sections


def section_config(sections: dict, node: str, cls, prefix: str = "", **fixed):
    """The dataclass ``cls`` from one section (fields named ``prefix + field``), then ``fixed``."""
    from lfl_nodes.nodes.params import build_config

    return dataclasses.replace(build_config(cls, sections[node], prefix), **fixed)


def flag_help(cls, name: str, note: str = "the params file's") -> str:
    """A flag's help that mirrors config field ``name``: the field's own help, then its default."""
    return f"{field_help(cls)[name]} (default: {note})"


def add_params_args(ap: argparse.ArgumentParser, default: str, note: str = "") -> None:
    """--params-file (``default`` is a file of lfl_nodes/config/), --set and --results-dir."""
    ap.add_argument("--params-file", default=str(CONFIG_DIR / default),
                    help=f"the experiment: a params file of the nodes (default: lfl_nodes/config/{default}){note}"
                    )  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="NODE.PARAMETER=VALUE",
                    help="override one parameter of the file, as if written in it (repeatable)")  # fmt: skip
    ap.add_argument("--results-dir", default="", help="where the .md and .json go (default docs/results)")


def read_args(args: argparse.Namespace, nodes: tuple[str, ...] = NODES) -> dict:
    """The sections of ``args.params_file`` with ``args.set`` applied; a bad file or item exits with its reason."""
    try:
        return read_sections(args.params_file, parse_sets(args.set), nodes)
    except ValueError as e:  # ParamsFileError is one
        raise SystemExit(f"error: {e}") from None
