"""Two OS processes over DDS: 100 random chunks arrive all, in order, bit-identical."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent / "procs"))
from random_chunks import random_trajectories  # noqa: E402


def test_hundred_random_chunks_cross_process(processes, tmp_path):
    out = tmp_path / "received.npz"
    sub = processes.python("chunk_subscriber.py", "--count", "100", "--out", str(out))
    processes.wait_for_line(sub, "READY")
    pub = processes.python("chunk_publisher.py", "--count", "100", "--seed", "7")
    assert processes.wait(pub) == 0, processes.log(pub)
    assert processes.wait(sub) == 0, processes.log(sub)
    got = np.load(out)
    sent = random_trajectories(7, 100)
    for i, t in enumerate(sent):
        assert got[f"{i}/meta"][0] == t.policy_index  # order preserved
        assert got[f"{i}/meta"][1] == t.env_index
        assert got[f"{i}/meta"][2] == t.obs_count
        for name in ("observations", "next_observations", "actions", "obs_mean", "obs_var"):
            a, b = getattr(t, name), got[f"{i}/{name}"]
            assert a.shape == b.shape and a.tobytes() == b.astype(a.dtype).tobytes(), (i, name)
        for name in ("terminated", "truncated"):
            assert np.array_equal(getattr(t, name), got[f"{i}/{name}"]), (i, name)
