"""One experiment definition: the benches and the demo read the params files the nodes run with."""

import json
from dataclasses import replace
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


def test_the_demos_file_is_the_halfcheetah_experiment_with_a_shorter_observer():
    # The demo keeps its own file (a shorter observer run); it must not drift from the benchmark's.
    demo = experiment_from_params(CONFIG / "demo_halfcheetah.yaml")
    bench = experiment_from_params(CONFIG / "mujoco_halfcheetah.yaml")
    shorter = replace(bench, observer_updates=20, observer=replace(bench.observer, num_updates=20))
    assert demo.observer_updates == 20 and demo == shorter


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

    def fake_run(cfg, progress, learner=None, metrics_dir=None):  # the harness is tested in test_continuous
        calls.append(cfg.learner.seed)
        assert not metrics_dir.exists()  # a seed that runs again starts its metrics afresh
        metrics_dir.mkdir(parents=True)
        (metrics_dir / "lfl.csv").write_text("update\n1\n")
        return {"seed": cfg.learner.seed, "normalized": {"lfl": {"sampled": 1.0, "mean_action": 0.5}}}

    monkeypatch.setattr(lfl_mujoco, "run_experiment", fake_run)
    cfgs = [experiment_from_params(CONFIG / "mujoco_reacher.yaml", s) for s in range(2)]
    first = lfl_mujoco.run_seeds(cfgs, tmp_path)
    assert calls == [0, 1] and [r["seed"] for r in first] == [0, 1]
    saved = json.loads((tmp_path / "seed_1.json").read_text())
    assert saved["result"]["seed"] == 1 and {"date", "machine", "commit"} <= set(saved)
    assert (tmp_path / "metrics" / "seed_1" / "lfl.csv").exists()  # each seed's metrics beside its result
    again = lfl_mujoco.run_seeds(cfgs, tmp_path)
    assert calls == [0, 1] and [r["seed"] for r in again] == [0, 1]  # loaded, not rerun
    changed = [experiment_from_params(CONFIG / "mujoco_reacher.yaml", s, {"observer_policy.num_updates": 3})
               for s in range(2)]  # fmt: skip
    lfl_mujoco.run_seeds(changed, tmp_path)
    assert calls == [0, 1, 0, 1]  # another experiment: rerun
    commit = saved["commit"]
    kept = json.loads((tmp_path / "superseded" / f"seed_1_{commit}.json").read_text())
    assert kept["config"] == saved["config"]  # the earlier experiment's seed is kept, not overwritten
    assert json.loads((tmp_path / "seed_1.json").read_text())["config"]["observer_updates"] == 3
    assert (tmp_path / "superseded" / "metrics" / f"seed_1_{commit}" / "lfl.csv").exists()  # its metrics too
    lfl_mujoco.run_seeds(cfgs, tmp_path)  # back to the first experiment at the same commit: a second name
    assert calls == [0, 1, 0, 1, 0, 1]
    again = json.loads((tmp_path / "superseded" / f"seed_1_{commit}_1.json").read_text())
    assert again["config"]["observer_updates"] == 3 and kept["config"] == saved["config"]  # neither lost


def test_demo_refuses_a_bad_set_or_params_file_before_starting_anything(tmp_path, capsys):
    from lfl_nodes.nodes import demo

    assert demo.main(["--out", str(tmp_path / "a"), "--set", "observer_policy.num_updates"]) == 2
    assert "NODE.PARAMETER=VALUE" in capsys.readouterr().err
    assert demo.main(["--out", str(tmp_path / "b"), "--params-file", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml: params file not found" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    run = demo.experiment(CONFIG / "demo_halfcheetah.yaml", demo.parse_sets(["observer_policy.num_updates=4"]))
    assert run["observed"] == list(range(30, 41)) and run["observer_updates"] == 4


def _args(bench, *argv):
    return bench.parser().parse_args(list(argv))


def test_each_bench_runs_the_experiment_of_its_default_params_file_and_flags_override():
    """The defaults give the numbers the committed results were measured with; a flag or --set changes
    only what it names."""
    from lfl_nodes.bench import bags, observer_memory, ppo_throughput, ros_overhead, transport
    from lfl_nodes.core.ppo import PPOConfig

    side_by_side = PPOConfig(env_id="HalfCheetah-v5", num_envs=8, num_minibatches=8, num_updates=8, torch_threads=1)
    assert ros_overhead.learner_config(_args(ros_overhead)) == side_by_side
    assert ros_overhead.learner_config(_args(ros_overhead, "--updates", "3", "--env", "Hopper-v5")) == replace(
        side_by_side, num_updates=3, env_id="Hopper-v5"
    )
    cfg, node = bags.settings(_args(bags, "--set", "learner.chunk_steps=512"))
    assert cfg == side_by_side and node.chunk_steps == 512
    assert bags.settings(_args(bags, "--learner-updates", "2"))[0].num_updates == 2
    paper = PPOConfig(env_id="HalfCheetah-v5", num_envs=32, num_updates=3, record_env=-1)
    assert ppo_throughput.ppo_config(_args(ppo_throughput)) == paper  # decay over its 3 updates, as SB3's
    assert ppo_throughput.ppo_config(_args(ppo_throughput, "--num-envs", "4", "--set", "learner.num_steps=64")) == (
        replace(paper, num_envs=4, num_steps=64)
    )
    size, window = observer_memory.settings(_args(observer_memory))
    assert (size.env_id, size.steps, size.obs, size.act, window) == ("HalfCheetah-v5", 2048, 17, 6, 11)
    assert observer_memory.settings(_args(observer_memory, "--window", "3"))[1] == 3
    reacher = str(CONFIG / "mujoco_reacher.yaml")
    assert transport.settings(_args(transport)) == ("HalfCheetah-v5", 2048, 17, 6)
    reacher_chunks = transport.settings(_args(transport, "--params-file", reacher, "--set", "learner.chunk_steps=100"))
    assert reacher_chunks == ("Reacher-v5", 100, 10, 2)
    with pytest.raises(SystemExit, match="num_envz"):
        ros_overhead.learner_config(_args(ros_overhead, "--set", "learner.num_envz=2"))


def test_the_gridworld_bench_reads_each_learners_params_file(tmp_path):
    from lfl_nodes.bench import gridworld
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.core.gridworld_learners import LEARNERS, GridLearnerConfig

    learners, observer, files = gridworld.settings(_args(gridworld))
    assert learners == {n: GridLearnerConfig(learner=n) for n in LEARNERS} and observer == TabularAlgorithm1Config()
    assert files["svi"] == "lfl_nodes/config/gridworld_svi.yaml"
    one = _args(gridworld, "--params-file", str(CONFIG / "gridworld_svi.yaml"), "--trajectory-length", "300",
                "--set", "learner.seed=4")  # fmt: skip
    learners, _, _ = gridworld.settings(one)  # one file for every learner, each keeps its own name
    assert [c.learner for c in learners.values()] == list(LEARNERS)
    assert {(c.trajectory_length, c.seed) for c in learners.values()} == {(300, 4)}
    for name in LEARNERS:  # Table 2 has one observer: files that disagree are refused
        text = (CONFIG / f"gridworld_{name}.yaml").read_text()
        (tmp_path / f"gridworld_{name}.yaml").write_text(text.replace("alpha_m: 0.7", "alpha_m: 0.5")
                                                         if name == "random" else text)  # fmt: skip
    with pytest.raises(SystemExit, match="observer"):
        gridworld.settings(_args(gridworld, "--params-file", str(tmp_path / "gridworld_{learner}.yaml")))
    with pytest.raises(SystemExit, match="not a grid-world file"):
        gridworld.settings(_args(gridworld, "--params-file", str(CONFIG / "mujoco_hopper.yaml")))


def test_every_bench_and_tool_flag_has_help_and_a_field_flag_the_fields():
    import ast

    from lfl_nodes.bench import observer_memory
    from lfl_nodes.core.config_help import field_help
    from lfl_nodes.nodes.observer import ObserverNodeConfig

    package = Path(__file__).resolve().parents[1] / "lfl_nodes" / "lfl_nodes"
    calls = [(f.name, c.lineno, any(k.arg == "help" for k in c.keywords)) for f in sorted(package.rglob("*.py"))
             for c in ast.walk(ast.parse(f.read_text()))
             if isinstance(c, ast.Call) and getattr(c.func, "attr", "") == "add_argument"]  # fmt: skip
    assert len(calls) > 60
    assert all(has_help for *_, has_help in calls), [c for c in calls if not c[2]]
    assert field_help(ObserverNodeConfig)["window"] in " ".join(observer_memory.parser().format_help().split())


def test_a_saved_seed_matches_when_only_a_field_added_since_is_missing_at_its_default():
    """Resume: a seed saved before a config field existed is the same experiment while the field is
    at its default (the code then runs as before), and another one otherwise."""
    import copy
    import json
    from dataclasses import asdict, replace

    from lfl_nodes.bench.experiment import experiment_from_params
    from lfl_nodes.bench.lfl_mujoco import same_config

    cfg = experiment_from_params(CONFIG / "mujoco_hopper.yaml", 0)
    config = json.loads(json.dumps(asdict(cfg)))
    old = copy.deepcopy(config)
    del old["algorithm1"]["residual"]  # saved before the field existed
    assert same_config(config, config, cfg) and same_config(old, config, cfg)
    on = replace(cfg, algorithm1=replace(cfg.algorithm1, residual=True))
    assert not same_config(old, json.loads(json.dumps(asdict(on))), on)  # the field now differs from before
    changed = copy.deepcopy(config)
    changed["algorithm1"]["alpha_m"] = 0.5
    assert not same_config(changed, config, cfg) and not same_config(None, config, cfg)
    assert not same_config({**config, "gone": 1}, config, cfg)  # a field the code no longer has
    from lfl_nodes.bench.results import config_diff

    assert config_diff(changed, config, cfg) == ["algorithm1.alpha_m"] and config_diff(old, config, cfg) == []
    assert config_diff({**changed, "gone": 1}, config, cfg) == ["algorithm1.alpha_m", "gone"]


def test_an_experiment_config_checks_its_own_ranges():
    from dataclasses import replace

    from lfl_nodes.bench.experiment import experiment_from_params

    cfg = experiment_from_params(CONFIG / "mujoco_hopper.yaml", 0)
    for bad in ({"observer_updates": 0}, {"eval_episodes": 0}, {"corr_max": cfg.corr_min - 1}, {"observed": []},
                {"corr_heldout": -1}, {"observed": [-1, 0]}):  # fmt: skip
        with pytest.raises(ValueError, match="must"):
            replace(cfg, **bad)
