"""Help text of config dataclass fields, read from their comments, so it is written once (in the
dataclass) and shown as the ROS parameter description and the CLI help of every tool.

A field's help is its trailing ``# comment``, else the comment block right above it. Hand-written
because the libraries that read such comments (tyro, simple-parsing) also own the CLI, and ours is
ROS's ``--ros-args``."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import io
import math
import re
import tokenize

_FIELD = re.compile(r"^\s+([A-Za-z_][A-Za-z0-9_]*)\s*:")


@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """{field name: help} for the dataclass ``cls`` and its dataclass bases ("" where uncommented)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass is object:
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):  # no source (frozen app): no help, not an error
            continue
        comments = {tok.start[0]: tok.string.lstrip("#").strip()
                    for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                    if tok.type == tokenize.COMMENT}  # fmt: skip
        lines = source.splitlines()
        names = {f.name for f in dataclasses.fields(klass)}
        for i, line in enumerate(lines, start=1):
            m = _FIELD.match(line)
            if not m or m.group(1) not in names:
                continue
            text = comments.get(i, "") if "#" in line else ""
            if not text:  # the comment block above
                above, j = [], i - 1
                while j >= 1 and lines[j - 1].strip().startswith("#"):
                    above.insert(0, comments.get(j, ""))
                    j -= 1
                text = " ".join(above)
            out[m.group(1)] = re.sub(r"\s*(fmt: skip|noqa.*)$", "", text).strip()
    return out


def check_range(cfg, names: str, low: float | None = None, high: float | None = None, *,
                above: float | None = None) -> None:  # fmt: skip
    """Raise ValueError naming the first of ``names`` (space-separated fields of ``cfg``) outside
    [low, high] (either bound may be None) or not above ``above``; NaN and +-inf are outside every
    range (no setting here means "unbounded" by inf: a period, rate or size of inf is a typo)."""
    for name in names.split():
        v = getattr(cfg, name)
        finite = isinstance(v, int) or math.isfinite(v)  # (an int is; math.isfinite overflows past 1e308)
        ok = finite and (above is None or v > above) and (low is None or v >= low) and (high is None or v <= high)
        if not ok:
            want = [f"> {above}"] if above is not None else []
            if low is not None and high is not None:
                want.append(f"in [{low}, {high}]")
            elif low is not None or high is not None:
                want.append(f">= {low}" if low is not None else f"<= {high}")
            raise ValueError(f"{name} must be {' and '.join(want)}, got {v}")
