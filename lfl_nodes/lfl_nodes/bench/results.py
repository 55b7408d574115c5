"""Writing benchmark results: a markdown table and a JSON file, stamped with date, machine, commit."""

from __future__ import annotations

import datetime
import json
import os
import platform
from dataclasses import MISSING, asdict, fields, is_dataclass
from pathlib import Path

from lfl_nodes.core.provenance import git_commit, repo_root

__all__ = ["config_diff", "git_commit", "markdown_table", "repo_root", "stamp", "write_results"]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()} ({os.cpu_count()} cores, {cpu}, Python {platform.python_version()})"


def stamp() -> dict:
    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "commit": git_commit(),
    }


def markdown_table(header: list[str], rows: list[list]) -> str:
    def fmt(x):
        return f"{x:.4g}" if isinstance(x, float) else str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def write_results(name: str, data: dict, markdown_body: str, out_dir: Path | None = None) -> Path:
    """Write docs/results/<name>.json (data + stamp) and <name>.md; return the md path."""
    out_dir = out_dir or repo_root() / "docs" / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = stamp()
    data = {**data, **meta}
    (out_dir / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    md = out_dir / f"{name}.md"
    md.write_text(
        f"{markdown_body.rstrip()}\n\n_Date {meta['date']}, machine {meta['machine']}, commit {meta['commit']}._\n"
    )
    return md


_MISSING = object()


def config_diff(saved: dict, config: dict, cfg, prefix: str = "") -> list[str]:
    """The dotted fields where a saved config (JSON of a dataclass) is not ``config`` (the JSON of
    ``cfg``). A field added to the code since it was saved counts as saved at its default (the code
    then behaves as before the field existed); a saved field the code no longer has differs."""
    out = []
    for f in fields(cfg):
        have, want, value, name = saved.get(f.name, _MISSING), config[f.name], getattr(cfg, f.name), prefix + f.name
        if is_dataclass(value) and isinstance(have, dict):
            out += config_diff(have, want, value, name + ".")
        elif have is _MISSING:
            default = f.default_factory() if f.default_factory is not MISSING else f.default
            as_json = None if default is MISSING else asdict(default) if is_dataclass(default) else default
            if default is MISSING or json.loads(json.dumps(as_json)) != want:
                out.append(name)
        elif have != want:
            out.append(name)
    return out + [prefix + k for k in sorted(set(saved) - set(config))]
