"""One experiment definition: the benches and the demo read the params files the nodes run with."""

import json
from pathlib import Path

import pytest

from lfl_nodes.bench import lfl_mujoco
from lfl_nodes.bench.experiment import experiment_from_params
from lfl_nodes.nodes.params import ParamsFileError, params_section

CONFIG = Path(__file__).resolve().parents[1] / "lfl_nodes" / "config"


def test_the_halfcheetah_file_is_the_papers_experiment():
    cfg = experiment_from_params(CONFIG / "mujoco_halfcheetah.yaml")
    assert cfg.learner.env_id == "HalfCheetah-v5" and (cfg.learner.num_envs, cfg.learner.num_steps) == (32, 2048)
    assert cfg.observed == list(range(30, 41)) and cfg.learner_run_updates == 76
    assert cfg.algorithm1.policy_model == "drift" and cfg.algorithm1.alpha_m == 0.7
    assert cfg.observer_updates == 30 and cfg.observer.seed == 1 and cfg.eval_episodes == 10
    hopper = experiment_from_params(CONFIG / "mujoco_hopper.yaml")
    assert hopper.observed == [10, 15, 20, 25, 30] and hopper.algorithm1.state_head == 128
    assert hopper.algorithm1.absorbing_quantile == 0.0 and hopper.algorithm1.clone_window == 0


def test_a_seed_shifts_every_seed_and_overrides_act_as_the_file():
    sets = {"observer.neural_state_head": 64, "observer_policy.num_updates": 5}
    cfg = experiment_from_params(CONFIG / "mujoco_halfcheetah.yaml", seed=3, overrides=sets)
    assert (cfg.learner.seed, cfg.observer.seed, cfg.algorithm1.seed) == (3, 4, 3)
    assert cfg.algorithm1.state_head == 64 and cfg.observer_updates == 5
    with pytest.raises(ParamsFileError, match="neural_bogus"):
        experiment_from_params(CONFIG / "mujoco_halfcheetah.yaml", overrides={"observer.neural_bogus": 1})
    with pytest.raises(ValueError, match="num_updates must be a int"):
        experiment_from_params(CONFIG / "mujoco_halfcheetah.yaml", overrides={"observer_policy.num_updates": 2.5})


def test_bad_params_files_are_refused_with_the_files_name(tmp_path):
    bad = {"observer:\n  ros__parameters:\n    window: 3\n": "no 'learner'", "learner: [1\n": "cannot read",
           "learner:\n  ros__parameters:\n    num_updatez: 3\n": "num_updatez"}  # fmt: skip
    for text, problem in bad.items():
        p = tmp_path / "p.yaml"
        p.write_text(text)
        with pytest.raises(ParamsFileError, match=problem) as e:
            experiment_from_params(p)
        assert str(p) in str(e.value)
    with pytest.raises(ParamsFileError, match="not found"):
        params_section(tmp_path / "missing.yaml", "learner")


def test_bench_saves_each_seed_and_a_rerun_resumes(tmp_path, monkeypatch):
    calls = []

    def fake_run(cfg, progress, learner=None):  # the harness is tested in test_continuous; this is the resume
        calls.append(cfg.learner.seed)
        return {"seed": cfg.learner.seed, "normalized": {"lfl": {"sampled": 1.0, "mean_action": 0.5}}}

    monkeypatch.setattr(lfl_mujoco, "run_experiment", fake_run)
    cfgs = [experiment_from_params(CONFIG / "mujoco_reacher.yaml", s) for s in range(2)]
    first = lfl_mujoco.run_seeds(cfgs, tmp_path)
    assert calls == [0, 1] and [r["seed"] for r in first] == [0, 1]
    saved = json.loads((tmp_path / "seed_1.json").read_text())
    assert saved["result"]["seed"] == 1 and {"date", "machine", "commit"} <= set(saved)
    again = lfl_mujoco.run_seeds(cfgs, tmp_path)
    assert calls == [0, 1] and [r["seed"] for r in again] == [0, 1]  # loaded, not rerun
    changed = [experiment_from_params(CONFIG / "mujoco_reacher.yaml", s, {"observer_policy.num_updates": 3})
               for s in range(2)]  # fmt: skip
    lfl_mujoco.run_seeds(changed, tmp_path)
    assert calls == [0, 1, 0, 1]  # another experiment: rerun


def test_demo_refuses_a_bad_set_or_params_file_before_starting_anything(tmp_path, capsys):
    from lfl_nodes.nodes import demo

    assert demo.main(["--out", str(tmp_path / "a"), "--set", "observer_policy.num_updates"]) == 2
    assert "NODE.PARAMETER=VALUE" in capsys.readouterr().err
    assert demo.main(["--out", str(tmp_path / "b"), "--params-file", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml: params file not found" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    run = demo.experiment(CONFIG / "demo_halfcheetah.yaml", demo.parse_sets(["observer_policy.num_updates=4"]))
    assert run["observed"] == list(range(30, 41)) and run["observer_updates"] == 4
