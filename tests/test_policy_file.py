"""core.policy_file: the observer's policy written and read back, every damaged part refused by name."""

from __future__ import annotations

import json

import numpy as np
import pytest
import safetensors.numpy
import torch

from lfl_nodes.core.checkpoint import CheckpointError, encode_tensors, header_digest, sha256
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy import GaussianActor
from lfl_nodes.core.policy_file import META, read_policy, write_policy

STATS = RunningMeanStd.of([0.1, 0.2, 0.3], [1.0, 2.0, 3.0], 50.0)


def actor(seed: int = 0) -> dict:
    torch.manual_seed(seed)
    return GaussianActor(3, 2, 8).state_dict()


@pytest.fixture
def written(tmp_path):
    a = actor()
    write_policy(tmp_path, a, STATS, 8, env_id="Pendulum-v1", update=7, commit="abc")
    return tmp_path, a


def weights_of(d):
    return d / json.loads((d / META).read_text())["weights"]


def test_a_written_policy_reads_back_the_same(written):
    d, a = written
    got, norm, meta = read_policy(d)
    assert got.keys() == a.keys() and all(torch.equal(got[k], a[k]) for k in a)
    assert np.array_equal(norm.mean, STATS.mean) and np.array_equal(norm.var, STATS.var) and norm.count == 50.0
    assert meta["update"] == 7 and meta["env_id"] == "Pendulum-v1" and meta["hidden"] == 8 and meta["commit"] == "abc"


def test_a_newer_policy_replaces_the_older_and_a_write_cut_short_leaves_the_older_readable(written):
    d, a = written
    b = actor(1)
    write_policy(d, b, STATS, 8, update=8)
    got, _, meta = read_policy(d)
    assert meta["update"] == 8 and all(torch.equal(got[k], b[k]) for k in b)
    assert [p.name for p in d.glob("policy_*.safetensors")] == [meta["weights"]]  # the older weights are gone
    # Killed after the weights and before the JSON: the newer weights sit beside the older pair.
    (d / "policy_0123456789ab.safetensors").write_bytes(encode_tensors({k: v.numpy() for k, v in a.items()}))
    assert read_policy(d)[2]["update"] == 8


def _tamper_json(d, **change):
    meta = json.loads((d / META).read_text())
    meta.update(change)
    (d / META).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "damage, problem",
    [
        (lambda d: weights_of(d).write_bytes(weights_of(d).read_bytes()[:-3] + b"xyz"), "sha256 mismatch"),
        (lambda d: weights_of(d).unlink(), "cannot read"),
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


def _resign(d, **change):
    """A JSON changed and signed again: only the checks behind the header's digest stand."""
    write_policy(d, actor(), STATS, 8)
    meta = json.loads((d / META).read_text())
    meta.update(change)
    meta["header_sha256"] = header_digest(meta)
    (d / META).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda d: write_policy(d, actor(), RunningMeanStd.of([0.0] * 4, [1.0] * 4), 8), "statistics of"),
        (lambda d: write_policy(d, actor(), STATS, 9), "hidden 9 for weights 8 wide"),
        (lambda d: write_policy(d, actor(), STATS, True), "hidden True"),
        (lambda d: write_policy(d, actor(), RunningMeanStd.of([0.0] * 3, [-1.0] * 3), 8), "negative variance"),
        (lambda d: write_policy(d, {**actor(), "log_std": torch.full((2,), float("nan"))}, STATS, 8), "not finite"),
        (lambda d: _resign(d, weights="../policy_0123456789ab.safetensors"), "must name"),
    ],
)
def test_a_policy_that_does_not_fit_its_own_header_is_refused(tmp_path, make, problem):
    make(tmp_path)
    with pytest.raises(CheckpointError, match=problem):
        read_policy(tmp_path)


def _bf16_payload() -> bytes:
    """A well-formed safetensors payload of a dtype the numpy loader does not know (it raises KeyError)."""
    head = json.dumps({"w": {"dtype": "BF16", "shape": [1], "data_offsets": [0, 2]}}).encode()
    return len(head).to_bytes(8, "little") + head + b"\0\0"


def test_weights_that_verify_but_do_not_parse_are_refused_naming_the_file(tmp_path):
    data = _bf16_payload()
    with pytest.raises(KeyError):  # what safetensors itself raises for it
        safetensors.numpy.load(data)
    name = f"policy_{sha256(data)[:12]}.safetensors"
    _resign(tmp_path, weights=name, sha256=sha256(data))
    (tmp_path / name).write_bytes(data)
    with pytest.raises(CheckpointError, match="not a valid safetensors payload") as e:
        read_policy(tmp_path)
    assert str(tmp_path / name) in str(e.value)


def test_observer_train_refuses_a_checkpoint_whose_tensors_do_not_decode_naming_it(tmp_path, capsys):
    """observer_train: weights that verify but do not parse are reported as ``error: <file>: ...``
    with exit code 1, before any output is made."""
    import lfl_nodes.nodes.observer_train as observer_train
    from lfl_nodes.core.checkpoint import RewardHeader, save_checkpoint

    header = RewardHeader(run_id="run", env_id="Pendulum-v1", version=1, policy_indices=[0, 1],
                          architecture={"kind": "state_mlp", "obs_dim": 3, "act_dim": 1})  # fmt: skip
    ckpt = save_checkpoint(tmp_path / "ckpt", header, _bf16_payload(), encode_tensors({"w": np.zeros(2, np.float32)}))
    with pytest.raises(SystemExit) as e:
        observer_train.main([str(ckpt), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "not a valid safetensors payload (KeyError" in err, err
    assert "error: " in err and str(ckpt.with_suffix(".safetensors")) in err, err
    assert not (tmp_path / "p").exists()  # refused before any output
