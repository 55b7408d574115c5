"""The observer's own checkpoints: what a restart would choke on is quarantined, what a fit gives that a
restart would refuse is never saved; each logged, and the node goes on."""

import json

import numpy as np
import pytest

from lfl_nodes.core.checkpoint import RewardHeader, encode_tensors, header_digest, save_checkpoint
from lfl_nodes.nodes.common import overrides
from lfl_nodes.nodes.observer import ObserverNode

S, A = 25, 4  # the grid world's


def _model(version=0, reward=None, policy=None, losses=None):
    header = RewardHeader(run_id="run-a", env_id="gridworld", version=version, policy_indices=[0, 1],
                          architecture={"kind": "tabular", "num_states": S, "num_actions": A},
                          losses=losses or {"consistency": 0.5})  # fmt: skip
    reward = np.random.default_rng(0).standard_normal((S, A)) if reward is None else reward
    policy = np.full((S, A), 1 / A) if policy is None else policy
    return header, encode_tensors({"reward": reward}), encode_tensors({"policy": policy})


@pytest.mark.parametrize("how", ["version_past_uint32", "message_refuses"])
def test_a_checkpoint_a_restart_cannot_publish_is_quarantined_and_the_older_one_restored(
    graph, tmp_path, capfd, monkeypatch, how
):
    """The newest checkpoint's header verifies but cannot become a RewardModel (a re-signed version
    past uint32; or the message conversion raising, as rosidl's range asserts do): its three files go
    to quarantine/ with an error line naming it, v1 is restored, and v2's number is never reused."""
    import lfl_nodes.nodes.observer as observer_module

    ckpt = tmp_path / "checkpoints"
    save_checkpoint(ckpt, *_model(1))
    bad = save_checkpoint(ckpt, *_model(2))
    if how == "version_past_uint32":
        fields = {k: v for k, v in json.loads(bad.read_text()).items() if k != "header_sha256"}
        fields["version"] = 2**32
        bad.write_text(json.dumps({**fields, "header_sha256": header_digest(fields)}))
    else:
        convert = observer_module.reward_model_to_msg

        def refuse_v2(header, *args):
            assert header.version != 2, "version out of range"
            return convert(header, *args)

        monkeypatch.setattr(observer_module, "reward_model_to_msg", refuse_v2)
    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path))))
    assert observer.latest_msg.version == 1 and observer.version == 2 and observer.fitted_on == (0, 1)
    quarantined = sorted(p.name for p in (tmp_path / "quarantine").iterdir())
    assert quarantined == [f"checkpoints_reward_v0002{s}" for s in (".json", ".safetensors", "_policy.safetensors")]
    assert sorted(p.name for p in ckpt.iterdir()) == [f"reward_v0001{s}" for s in (".json", ".safetensors",
                                                                                   "_policy.safetensors")]  # fmt: skip
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "quarantined" in ln]
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in err, err
    assert ("version must be in" if how == "version_past_uint32" else "AssertionError") in lines[0]


@pytest.mark.parametrize("bad", ["nan_reward", "inf_policy", "inf_loss"])
def test_a_fit_that_is_not_finite_is_a_failed_fit_neither_saved_nor_published(graph, tmp_path, capfd, bad):
    """A diverged fit (a NaN weight, an infinite loss) is counted and logged as a failed fit: no
    checkpoint a restart would refuse, no RewardModel, no version used; the next good fit is v1."""
    model = {"nan_reward": {"reward": np.full((S, A), np.nan)}, "inf_policy": {"policy": np.full((S, A), np.inf)},
             "inf_loss": {"losses": {"consistency": float("inf")}}}[bad]  # fmt: skip
    observer = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path))))
    observer._publish_fit(*_model(**model))
    assert observer.fits_failed == 1 and observer.version == 0 and observer.latest_msg is None
    assert not (tmp_path / "checkpoints").exists() or not list((tmp_path / "checkpoints").iterdir())
    err = capfd.readouterr().err
    assert "fit failed, nothing saved or published: reward model v1" in err and "Traceback" not in err, err
    assert ("losses ['consistency']" if bad == "inf_loss" else "is not finite") in err
    observer._publish_fit(*_model())
    assert observer.version == 1 and observer.latest_msg.version == 1 and observer.fits_failed == 1
    assert (tmp_path / "checkpoints" / "reward_v0001.json").exists()
