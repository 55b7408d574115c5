"""ROS 2 params files read outside a node (bag_observer, the benches, the demo), with rclpy's own
parser, so a file means the same thing to a tool as to the nodes it configures."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rclpy.parameter import Parameter, parameter_dict_from_yaml_file


class ParamsFileError(ValueError):
    """A params file that cannot be read, lacks a section or names an unknown parameter."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = str(path), problem


def params_section(path: str | Path, node: str, known: set[str] | None = None, ignored: frozenset[str] = frozenset()
                   ) -> dict:  # fmt: skip
    """The ``node`` section of a params file (with ``/**`` wildcards applied, as rclpy applies
    them) as {name: python value}. With ``known``, a name outside ``known`` | ``ignored`` is an
    error; ``ignored`` names are dropped from the result."""
    if not Path(path).is_file():
        raise ParamsFileError(path, "params file not found")
    try:
        msgs = parameter_dict_from_yaml_file(str(path), use_wildcard=True, target_nodes=[node])
    except RuntimeError as e:  # rclpy's word for a file without this node's section
        raise ParamsFileError(path, f"params file: no {node!r} (or '/**') section ({str(e).strip()})") from None
    except Exception as e:  # yaml's errors for bad syntax, and rclpy's for a malformed layout
        raise ParamsFileError(path, f"cannot read params file: {str(e).strip()}") from None
    values = {name: Parameter.from_parameter_msg(m).value for name, m in msgs.items()}
    if known is not None:
        unknown = sorted(set(values) - known - set(ignored) - {"use_sim_time"})
        if unknown:
            raise ParamsFileError(path, f"params file: unknown {node} parameter(s) {', '.join(unknown)}")
    return {k: v for k, v in values.items() if k not in ignored and k != "use_sim_time"}


def typed(value, kind: type, name: str):
    """A params-file value as the field's type, refusing what ROS would (2.5 for an int, 1 for a bool)."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    ok = {bool: isinstance(value, bool), int: number and isinstance(value, int), float: number,
          str: isinstance(value, str)}.get(kind, False)  # fmt: skip
    if not ok:
        raise ValueError(f"{name} must be a {kind.__name__}, got {value!r}")
    return kind(value)


def parse_sets(items: list[str], nodes: tuple[str, ...]) -> dict[str, dict]:
    """Command-line overrides ["node.key=value", ...] -> {node: {key: value}}, values typed as YAML
    would type them in a params file. Raises ValueError on a malformed item or an unknown node."""
    import yaml

    out: dict[str, dict] = {}
    for item in items:
        key, eq, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not eq or not dot or node not in nodes:
            raise ValueError(f"--set {item!r}: expected NODE.PARAMETER=VALUE, NODE one of {', '.join(nodes)}")
        out.setdefault(node, {})[name] = yaml.safe_load(value)
    return out


def build_config(cls, values: dict, prefix: str = "", **defaults):
    """The dataclass ``cls`` from a section's values (fields named ``prefix + field``), each typed as
    ROS would take it; ``defaults`` stand in for fields the section does not set."""
    kinds = {f.name: type(f.default) for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    given = {n: typed(values[prefix + n], kinds[n], prefix + n) for n in kinds if prefix + n in values}
    return cls(**{**defaults, **given})
