"""core.policy_file: the observer's policy written and read back, every damaged part refused by name."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lfl_nodes.core.checkpoint import CheckpointError
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy import GaussianActor
from lfl_nodes.core.policy_file import META, WEIGHTS, read_policy, write_policy


@pytest.fixture
def written(tmp_path):
    torch.manual_seed(0)
    actor = GaussianActor(3, 2, 8).state_dict()
    stats = RunningMeanStd.of([0.1, 0.2, 0.3], [1.0, 2.0, 3.0], 50.0)
    write_policy(tmp_path, actor, stats, 8, env_id="Pendulum-v1", update=7)
    return tmp_path, actor, stats


def test_a_written_policy_reads_back_the_same(written):
    d, actor, stats = written
    got, norm, meta = read_policy(d)
    assert got.keys() == actor.keys() and all(torch.equal(got[k], actor[k]) for k in actor)
    assert np.array_equal(norm.mean, stats.mean) and np.array_equal(norm.var, stats.var) and norm.count == 50.0
    assert meta["update"] == 7 and meta["env_id"] == "Pendulum-v1" and meta["hidden"] == 8


def _tamper_json(d, **change):
    meta = json.loads((d / META).read_text())
    meta.update(change)
    (d / META).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "damage, problem",
    [
        (lambda d: (d / WEIGHTS).write_bytes((d / WEIGHTS).read_bytes()[:-3] + b"xyz"), "sha256 mismatch"),
        (lambda d: (d / WEIGHTS).unlink(), "cannot read"),
        (lambda d: (d / META).write_text("{not json"), "not JSON"),
        (lambda d: (d / META).write_text("[]"), "not a policy file"),
        (lambda d: _tamper_json(d, update=8), "header_sha256 mismatch"),
    ],
)
def test_a_damaged_policy_is_refused_naming_the_file(written, damage, problem):
    d = written[0]
    damage(d)
    with pytest.raises(CheckpointError, match=problem) as e:
        read_policy(d)
    assert str(d) in str(e.value)


def test_weights_that_do_not_fit_their_statistics_are_refused(tmp_path):
    actor = GaussianActor(3, 2, 8).state_dict()
    write_policy(tmp_path, actor, RunningMeanStd.of([0.0] * 4, [1.0] * 4), 8)  # 4 statistics for 3 obs dims
    with pytest.raises(CheckpointError, match="not a GaussianActor policy"):
        read_policy(tmp_path)
    nan_std = {**actor, "log_std": torch.full((2,), float("nan"))}
    write_policy(tmp_path, nan_std, RunningMeanStd.of([0.0] * 3, [1.0] * 3), 8)
    with pytest.raises(CheckpointError, match="not finite"):
        read_policy(tmp_path)
