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


def _payload(dtype: str, size: int, n: int = 4) -> bytes:
    """A well-formed safetensors payload of one tensor of n ``dtype`` values (``size`` bytes each),
    made by hand: numpy cannot write BF16 or F8."""
    import struct

    head = json.dumps({"w": {"dtype": dtype, "shape": [n], "data_offsets": [0, n * size]}}).encode()
    return struct.pack("<Q", len(head)) + head + b"\0" * (n * size)


@pytest.mark.parametrize("dtype, size", [("BF16", 2), ("F8_E4M3", 1), ("F8_E5M2", 1), ("F4", 1)])
def test_a_payload_of_a_dtype_numpy_has_not_is_refused_naming_it(dtype, size):
    """safetensors' numpy loader raises KeyError (not its own error) for BF16 and F8: a checkpoint or
    message carrying one is refused as corrupt, with a correct sha256, never a crash."""
    data = _payload(dtype, size)
    with pytest.raises(CheckpointError, match="payload x: not a valid safetensors payload"):
        decode_tensors(data, sha256(data), "payload x")


@pytest.mark.parametrize("where, value", [("reward", np.nan), ("reward", -np.inf), ("policy", np.inf)])
def test_a_checkpoint_with_a_tensor_that_is_not_finite_is_refused(tmp_path, where, value):
    """A NaN or inf weight (correctly signed) is refused on load, naming the file and the tensor."""
    weights, policy = tensors(), {"policy": np.full((25, 4), 0.25)}
    bad = weights["potentials"] if where == "reward" else policy["policy"]
    bad[1, 3] = value
    path = save_checkpoint(tmp_path, header(), encode_tensors(weights), encode_tensors(policy))
    name = "potentials" if where == "reward" else "policy"
    with pytest.raises(CheckpointError, match=f"reward_v0001.*: tensor {name} is not finite"):
        load_checkpoint(path)
    # Opt-in: other callers (observer_policy counts non-finite models by their own reason) still parse.
    data = encode_tensors(weights if where == "reward" else policy)
    assert not np.isfinite(decode_tensors(data, sha256(data), "x")[name][1, 3])
    with pytest.raises(CheckpointError, match=f"x: tensor {name} is not finite"):
        decode_tensors(data, sha256(data), "x", finite=True)


@pytest.mark.parametrize("edit, problem", [
    ({"version": 2**32}, "version must be in"),  # RewardModel.version is uint32
    ({"version": 0}, "version must be in"),
    ({"policy_indices": [0, 2**32]}, "policy_indices must be"),
    ({"policy_indices": [-1, 0]}, "policy_indices must be"),
    ({"policy_indices": [1, 0]}, "strictly increasing"),
    ({"policy_indices": [1, 1]}, "strictly increasing"),
    ({"policy_indices": [3]}, "2 or more"),  # a fit needs two policies
    ({"policy_indices": [0, 1.5]}, "policy_indices must be"),
    ({"obs_count": -1.0}, "obs_count must be finite and >= 0"),
    ({"obs_count": float("inf")}, "obs_count must be finite"),  # JSON Infinity
    ({"obs_count": float("nan")}, "obs_count must be finite"),
    ({"obs_count": 10**400}, "obs_count must be finite"),  # an int no float holds
    ({"obs_mean": [10**400, 0.0]}, "finite numbers"),
    ({"losses": {"consistency": float("inf")}}, "losses \\['consistency'\\]"),
    ({"losses": {"consistency": "0.5"}}, "must be numbers"),
    ({"losses": {"consistency": True}}, "must be numbers"),
    ({"architecture": None}, "missing \\['architecture'\\]"),  # RewardHeader has no default for it
    ({"policy_indices": None}, "missing \\['policy_indices'\\]"),
])  # fmt: skip
def test_a_re_signed_header_with_bad_indices_counts_or_losses_is_refused(tmp_path, edit, problem):
    """Each field a restart or a RewardModel would trip over, in a header whose checksum matches."""
    from lfl_nodes.core.checkpoint import header_digest

    path = save_checkpoint(tmp_path, header(), encode_tensors(tensors()))
    fields = {k: v for k, v in json.loads(path.read_text()).items() if k != "header_sha256"} | edit
    fields = {k: v for k, v in fields.items() if v is not None}
    path.write_text(json.dumps({**fields, "header_sha256": header_digest(fields)}))
    with pytest.raises(CheckpointError, match=problem) as e:
        load_checkpoint(path)
    assert str(e.value).startswith(str(path))


def test_a_loss_not_measured_is_nan_and_loads(tmp_path):
    """T-REX with no held-out pairs reports NaN held-out losses: its checkpoint is a valid one."""
    h = header()
    h.losses = {"preference": 0.3, "held_out_preference": float("nan")}
    path = save_checkpoint(tmp_path, h, encode_tensors(tensors()))
    assert np.isnan(load_checkpoint(path)[0].losses["held_out_preference"])


def test_a_fitted_model_is_checked_as_a_restart_would_check_it():
    """check_reward_model (run before a fit is saved) refuses what load_checkpoint would refuse."""
    from lfl_nodes.core.checkpoint import check_reward_model

    w, p = encode_tensors(tensors()), encode_tensors({"policy": np.full((25, 4), 0.25)})
    check_reward_model(header(), w, p)
    nan = encode_tensors({**tensors(), "reward": np.full((25, 4), np.nan)})
    with pytest.raises(CheckpointError, match="v1: tensor reward is not finite"):
        check_reward_model(header(), nan, p, "v1")
    with pytest.raises(CheckpointError, match="v1 policy: tensor policy is not finite"):
        check_reward_model(header(), w, encode_tensors({"policy": np.full((25, 4), np.inf)}), "v1")
    for change, problem in (({"losses": {"consistency": float("inf")}}, "losses"),
                            ({"version": 2**32}, "version must be in"),
                            ({"losses": {"consistency": np.float32(0.5)}}, "header is not JSON")):  # fmt: skip
        h = header()
        for k, v in change.items():
            setattr(h, k, v)
        with pytest.raises(CheckpointError, match=problem):
            check_reward_model(h, w, p, "v1")
    h = header()
    h.losses = {"consistency": 0.5, "held_out": float("nan")}  # not measured: fine
    check_reward_model(h, w, p)


def test_versions_past_9999_are_found_in_number_order(tmp_path):
    """reward_v10000 sorts after reward_v9999 (not lexically before it), and a restart continues after it."""
    from lfl_nodes.core.checkpoint import checkpoint_headers, highest_version

    for v in (9999, 10000, 998):
        save_checkpoint(tmp_path, header(v), encode_tensors(tensors()))
    assert [p.name for p in checkpoint_headers(tmp_path)] == ["reward_v0998.json", "reward_v9999.json",
                                                              "reward_v10000.json"]  # fmt: skip
    assert latest_checkpoint(tmp_path) == tmp_path / "reward_v10000.json" and highest_version(tmp_path) == 10000
    assert load_checkpoint(latest_checkpoint(tmp_path))[0].version == 10000
    (tmp_path / "checkpoints_reward_v10001.json").write_text("{")  # as quarantined
    assert highest_version(tmp_path) == 10001
    # Version 1000 is no prefix of 10000: it is written (and 10000 still never overwritten).
    save_checkpoint(tmp_path, header(1000), encode_tensors(tensors()))
    with pytest.raises(CheckpointError, match="never overwritten"):
        save_checkpoint(tmp_path, header(10000), encode_tensors(tensors()))


def _resign_chunk(path, **meta_changes):
    """Rewrite a stored chunk with changed metadata and a checksum that matches it."""
    from safetensors import safe_open
    from safetensors.numpy import save_file

    from lfl_nodes.core.trajectory_store import _digest

    with safe_open(str(path), framework="numpy") as f:
        metadata = dict(f.metadata())
        arrays = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is no dict)
    metadata["lfl"] = json.dumps(json.loads(metadata["lfl"]) | meta_changes)
    metadata["sha256"] = _digest(arrays, metadata["lfl"])
    save_file(arrays, str(path), metadata=metadata)


@pytest.mark.parametrize("change, problem", [
    ({"policy_index": 4}, "policy_index 4"),
    ({"env_index": 1}, "env_index 1"),
    ({"chunk_index": 2}, "chunk_index 2"),
    ({"chunk_index": -1}, "chunk_index -1"),
    ({"run_id": "run-2"}, "run_id 'run-2'"),  # the file sits in run-1/
])  # fmt: skip
def test_a_re_signed_stored_chunk_whose_metadata_disagrees_with_its_name_is_refused(tmp_path, change, problem):
    """A chunk is found and replaced by its file name (p<policy>_e<env>_c<chunk> in <run>/): metadata
    that says otherwise (a negative index included) is refused naming the file, checksum or not."""
    from test_buffer import traj

    path = save_chunk(tmp_path, "run-1", 1, False, traj(10, policy=3))
    assert load_chunk(path)[:2] == ("run-1", 1)
    _resign_chunk(path, **change)
    with pytest.raises(CheckpointError, match=f"disagrees with its file name: .*{problem}") as e:
        load_chunk(path)
    assert str(e.value).startswith(str(path))
    renamed = path.with_name("p000003_e000_c00007.safetensors")  # the name changed, not the data
    path.rename(renamed)
    _resign_chunk(renamed, run_id="run-1", policy_index=3, env_index=0, chunk_index=1)
    with pytest.raises(CheckpointError, match="chunk_index 1"):
        load_chunk(renamed)
