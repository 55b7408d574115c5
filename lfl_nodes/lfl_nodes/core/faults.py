"""Crash points for the kill -9 tests (failpoints, as in etcd or TiKV).

``LFL_KILL_AT=<point>:<n>`` in a process's environment makes the n-th pass through
``kill_point("<point>")`` SIGKILL that process: no cleanup, no flush, as a kill -9 from outside at
that instant, but at a chosen place instead of a random one. Unset, it is one string comparison.
Points: ``publish`` (the learner, before each chunk goes out), ``receive`` (a chunk arrived,
nothing done with it yet), ``store_chunk`` and ``checkpoint`` (the file is written to its
temporary name, not yet renamed into place).
"""

from __future__ import annotations

import os
import signal

_passes: dict[str, int] = {}


def kill_point(name: str) -> None:
    spec = os.environ.get("LFL_KILL_AT", "")
    if not spec:
        return
    point, _, n = spec.partition(":")
    if point != name:
        return
    _passes[name] = _passes.get(name, 0) + 1
    if _passes[name] >= int(n or 1):
        os.kill(os.getpid(), signal.SIGKILL)
