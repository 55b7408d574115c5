"""Reward-model checkpoints and stored chunks: bit-identical round trips, corrupt files refused by name."""

import json

import numpy as np
import pytest

from lfl_nodes.core.checkpoint import (
    CheckpointError,
    RewardHeader,
    decode_tensors,
    encode_tensors,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    sha256,
)
from lfl_nodes.core.trajectory_store import load_chunk, save_chunk, stored_chunks, stored_runs
from lfl_nodes.nodes.conversions import msg_to_reward_model, reward_model_to_msg


def header(version=1):
    arch = {"kind": "tabular", "num_states": 25, "num_actions": 4}
    return RewardHeader(
        run_id="r1",
        env_id="gridworld",
        version=version,
        policy_indices=[0, 1, 2],
        architecture=arch,
        losses={"consistency": 0.5},
        obs_mean=[0.0, 1.0],
        obs_var=[1.0, 2.0],
        obs_count=3.0,
    )


def tensors(seed=0):
    rng = np.random.default_rng(seed)
    return {"reward": rng.standard_normal((25, 4)), "potentials": rng.standard_normal((2, 25)).astype(np.float32)}


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    weights, policy = encode_tensors(tensors()), encode_tensors({"policy": np.full((25, 4), 0.25)})
    path = save_checkpoint(tmp_path, header(), weights, policy)
    h, w, p = load_checkpoint(path)
    assert w == weights and p == policy and h.sha256 == sha256(weights) and h.policy_indices == [0, 1, 2]
    back = decode_tensors(w, h.sha256, "x")
    for k, v in tensors().items():
        assert back[k].dtype == v.dtype and back[k].tobytes() == v.tobytes()
    assert latest_checkpoint(tmp_path) == path
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave no temp files


def test_message_round_trip(tmp_path):
    weights, policy = encode_tensors(tensors()), encode_tensors({"policy": np.full((25, 4), 0.25)})
    msg = reward_model_to_msg(header(), weights, policy)
    h, t, p = msg_to_reward_model(msg)
    assert bytes(msg.weights) == weights and h.losses == {"consistency": 0.5} and h.obs_var == [1.0, 2.0]
    assert np.array_equal(t["reward"], tensors()["reward"]) and p["policy"].shape == (25, 4)


@pytest.mark.parametrize(
    "corrupt, problem",
    [
        (lambda d: (d / "reward_v0001.safetensors").write_bytes(b"junk" * 10), "sha256 mismatch"),
        (lambda d: (d / "reward_v0001.safetensors").unlink(), "missing"),
        (lambda d: (d / "reward_v0001.json").write_text("{not json"), "unreadable header"),
        (lambda d: (d / "reward_v0001_policy.safetensors").unlink(), "missing"),
    ],
)
def test_corrupt_checkpoint_is_refused_naming_the_file(tmp_path, corrupt, problem):
    save_checkpoint(tmp_path, header(), encode_tensors(tensors()), encode_tensors({"policy": np.ones((2, 2))}))
    corrupt(tmp_path)
    with pytest.raises(CheckpointError, match=problem) as e:
        load_checkpoint(tmp_path / "reward_v0001.json")
    assert "reward_v0001" in str(e.value)


def test_valid_checksum_but_not_safetensors_is_refused():
    junk = b"\x00" * 64
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        decode_tensors(junk, sha256(junk), "payload")


def test_stored_chunks_round_trip_and_order(tmp_path):
    from test_buffer import traj

    for policy in (2, 0, 1):
        for c, piece in enumerate(traj(10, policy=policy).split(4)):
            save_chunk(tmp_path, "run-1", c, c == 2, piece)
    files = stored_chunks(tmp_path, "run-1")
    assert [f.name for f in files][:3] == [f"p000000_e000_c0000{i}.safetensors" for i in range(3)]
    run, index, last, piece = load_chunk(files[2])
    assert (run, index, last) == ("run-1", 2, True)
    assert np.array_equal(piece.observations, traj(10, policy=0).observations[8:])
    assert stored_runs(tmp_path) == ["run-1"]
    files[0].write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="p000000_e000_c00000"):
        load_chunk(files[0])
    with pytest.raises(ValueError, match="not a usable run id"):
        save_chunk(tmp_path, "../escape", 0, True, traj(3))


def test_header_json_is_readable_by_other_tools(tmp_path):
    path = save_checkpoint(tmp_path, header(7), encode_tensors(tensors()))
    data = json.loads(path.read_text())
    assert data["version"] == 7 and data["sha256"] == sha256((tmp_path / "reward_v0007.safetensors").read_bytes())


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda h: {**h, "version": 7}, "header sha256 mismatch"),  # a changed version is not believed
        (lambda h: {k: v for k, v in h.items() if k != "header_sha256"}, "no header_sha256"),
        (lambda h: [1, 2], "not a JSON object"),
    ],
)
def test_the_json_header_is_covered_by_its_own_checksum(tmp_path, edit, problem):
    import json

    path = save_checkpoint(tmp_path, header(), encode_tensors(tensors()))
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    with pytest.raises(CheckpointError, match=problem) as e:
        load_checkpoint(path)
    assert "reward_v0001.json" in str(e.value)


def test_mistyped_header_fields_are_refused_and_a_version_is_never_overwritten(tmp_path):
    import json

    from lfl_nodes.core.checkpoint import header_digest

    path = save_checkpoint(tmp_path, header(), encode_tensors(tensors()))
    fields = json.loads(path.read_text())
    fields.pop("header_sha256")
    fields["policy_indices"] = "0,1"  # re-signed, so only the type check can refuse it
    path.write_text(json.dumps({**fields, "header_sha256": header_digest(fields)}))
    with pytest.raises(CheckpointError, match="policy_indices has type str"):
        load_checkpoint(path)
    before = (tmp_path / "reward_v0001.safetensors").read_bytes()
    with pytest.raises(CheckpointError, match="never overwritten"):
        save_checkpoint(tmp_path, header(), encode_tensors({"reward": np.zeros((2, 2))}))
    assert (tmp_path / "reward_v0001.safetensors").read_bytes() == before


@pytest.mark.parametrize("edit, problem", [
    ({"obs_var": [1.0, -2.0]}, "obs_var >= 0"),
    ({"obs_mean": [0.0, "1"]}, "finite numbers"),
    ({"obs_mean": [0.0]}, "of one length"),
])  # fmt: skip
def test_a_re_signed_header_with_bad_statistics_is_refused(tmp_path, edit, problem):
    """The digest proves the header is as written, not that it is sane: a re-signed header with a
    negative variance would normalise every observation to NaN."""
    from lfl_nodes.core.checkpoint import header_digest

    path = save_checkpoint(tmp_path, header(), encode_tensors(tensors()))
    fields = {k: v for k, v in json.loads(path.read_text()).items() if k != "header_sha256"} | edit
    path.write_text(json.dumps({**fields, "header_sha256": header_digest(fields)}))
    with pytest.raises(CheckpointError, match=problem):
        load_checkpoint(path)


def test_a_checkpoint_that_cannot_be_read_is_refused_naming_the_file(tmp_path):
    (tmp_path / "reward_v0001.json").mkdir()  # a directory where the header should be
    with pytest.raises(CheckpointError, match="reward_v0001.json: cannot be read"):
        load_checkpoint(tmp_path / "reward_v0001.json")
    (tmp_path / "reward_v0002.json").write_text("[" * 100000)  # nested past the parser's recursion limit
    with pytest.raises(CheckpointError, match="reward_v0002.json: unreadable header"):
        load_checkpoint(tmp_path / "reward_v0002.json")


def test_a_stored_chunk_changed_on_disk_is_refused(tmp_path):
    from safetensors.numpy import load_file, save_file
    from test_buffer import traj

    path = save_chunk(tmp_path, "run-1", 0, True, traj(10))
    meta = {}
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata()
    arrays = load_file(str(path))
    arrays["observations"] = arrays["observations"].copy()
    arrays["observations"][0, 0] = 1e30  # the data changed, the stored checksum did not
    save_file(arrays, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="sha256 mismatch") as e:
        load_chunk(path)
    assert path.name in str(e.value)


def test_a_quarantined_checkpoints_number_is_never_reused(tmp_path):
    """Quarantine keeps the version inside the file's name; a restart with nothing newer still skips it."""
    from lfl_nodes.core.checkpoint import highest_version

    (tmp_path / "checkpoints_reward_v0003.json").write_text("{")
    (tmp_path / "checkpoints_reward_v0002_policy.safetensors").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("reward_v9999 is not a checkpoint file name")
    assert highest_version(tmp_path) == 3
    assert highest_version(tmp_path / "missing") == 0


def test_a_header_records_the_commit_and_one_without_it_still_loads(tmp_path):
    from lfl_nodes.core.checkpoint import header_digest

    h = header()
    h.commit = "abc1234-dirty"
    path = save_checkpoint(tmp_path, h, encode_tensors(tensors()))
    assert json.loads(path.read_text())["commit"] == "abc1234-dirty" and load_checkpoint(path)[0].commit == h.commit
    fields = json.loads(path.read_text())
    fields.pop("header_sha256")
    for edit, ok in (({k: v for k, v in fields.items() if k != "commit"}, True), ({**fields, "commit": 7}, False)):
        path.write_text(json.dumps({**edit, "header_sha256": header_digest(edit)}))  # re-signed: a valid header
        if ok:  # written without the field: the commit is not known
            assert load_checkpoint(path)[0].commit == ""
        else:
            with pytest.raises(CheckpointError, match="commit has type int"):
                load_checkpoint(path)
