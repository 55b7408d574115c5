"""Keep freed heap memory in the process between training steps (glibc only).

Every step of Algorithm 1 and of T-REX allocates and frees the same activations, about 10 MB each
at paper size. glibc's defaults (a dynamic mmap threshold, the heap trimmed once 2x that is free
at its top) hand that memory back to the kernel after each step and fault it in again on the
next: a fifth of a paper-size consistency step on a 2-core VM (docs/results/analysis_performance.md).
Fixing both thresholds keeps it (PPO's minibatches are small: no gain measured there, so it is not set).
The reward fits call it, so it changes the allocator of whatever process runs one. jemalloc or
tcmalloc through LD_PRELOAD would do the same, but only if set before the process starts and
with a package more; this is two mallopt calls."""

from __future__ import annotations

import ctypes
import os
import platform
import threading

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest: blocks above it are still mapped and unmapped
TRIM_THRESHOLD = 1 << 30  # the heap's top is given back only beyond 1 GiB free
ENV = "LFL_RETAIN_FREED_MEMORY"  # "0" leaves the allocator as the process had it

_lock = threading.Lock()
_state: bool | None = None


def retain_freed_memory() -> bool:
    """Set the thresholds once per process; True if they are in effect. The cost: a process keeps
    up to its peak heap after a fit instead of returning it. Results are unchanged (only where
    memory comes from changes)."""
    global _state
    with _lock:
        if _state is None:
            _state = _apply()
        return _state


def _apply() -> bool:
    if os.environ.get(ENV, "1") == "0" or platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
