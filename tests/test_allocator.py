"""core.allocator: freed heap memory stays in the process, and results do not depend on it."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's"
)

# In a fresh process: 20 MB allocated, touched and freed; RSS in MB before the free and after it.
PROBE = """
import os
import numpy as np
from lfl_nodes.core.allocator import retain_freed_memory
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
on = retain_freed_memory()
a = np.ones(5 << 20, np.float32)
held = rss()
del a
print(on, held, rss())
"""


def _probe(env: dict[str, str]) -> tuple[bool, float, float]:
    out = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, **env}, capture_output=True,
                         text=True, check=True).stdout.split()  # fmt: skip
    return out[0] == "True", float(out[1]), float(out[2])


def test_freed_memory_stays_in_the_process_and_the_switch_turns_it_off():
    on, held, after = _probe({"LFL_RETAIN_FREED_MEMORY": "1"})
    assert on and after > held - 2, (held, after)
    # glibc's default maps a first 20 MB block on its own and unmaps it at the free.
    on, held, after = _probe({"LFL_RETAIN_FREED_MEMORY": "0"})
    assert not on and after < held - 15, (held, after)


def test_a_fit_is_the_same_with_and_without_it():
    code = (
        "import sys, hashlib; sys.path.insert(0, 'tests')\n"
        "from test_continuous import drifting_policies\n"
        "from lfl_nodes.core.algorithm1 import Algorithm1Config, fit_reward\n"
        "m = fit_reward(drifting_policies(), Algorithm1Config(policy_model='drift', policy_steps=60,"
        " reward_init_steps=60, consistency_steps=30))\n"
        "h = hashlib.sha256()\n"
        "for k in sorted(m.reward_state): h.update(m.reward_state[k].numpy().tobytes())\n"
        "print(h.hexdigest())\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = lambda v: subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True,  # noqa: E731
                                   env={**os.environ, "LFL_RETAIN_FREED_MEMORY": v}).stdout  # fmt: skip
    assert run("1") == run("0")
