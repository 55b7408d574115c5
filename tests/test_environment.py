"""The project keeps DDS discovery on this host, everywhere it starts processes."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_env_script_sets_localhost_discovery():
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}  # an inherited value is overridden
    out = subprocess.run(
        [
            "bash",
            "-c",
            "source scripts/env.sh && echo $ROS_AUTOMATIC_DISCOVERY_RANGE && "
            "python -c 'import lfl_msgs.msg, rclpy; print(\"imports-ok\")'",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.split() == ["LOCALHOST", "imports-ok"]


def test_every_entry_script_sets_localhost_discovery_before_it_runs_anything():
    """Each script sets the range itself or sources env.sh (which does, test above) before its first
    command that could start a ROS process (python, exec, pytest, another script)."""
    source = re.compile(r'^\s*(source|\.) "?\$ROOT/scripts/env\.sh"?|ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST')
    runs = re.compile(r"^\s*(exec |python|pytest|\"\$ROOT/scripts/(test|demo|bench))")
    for script in [
        "scripts/setup",
        "scripts/test",
        ".ci/run",
        "scripts/env.sh",
        *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "scripts").glob("bench_*")),
        "scripts/demo",
    ]:
        lines = (ROOT / script).read_text().splitlines()
        first_set = next((i for i, ln in enumerate(lines) if source.search(ln)), None)
        first_run = next((i for i, ln in enumerate(lines) if runs.search(ln)), len(lines))
        assert first_set is not None and first_set < first_run, (script, first_set, first_run)


def test_ros2_shim_lists_and_runs_executables():
    out = subprocess.run(
        [str(ROOT / "scripts/ros2"), "pkg", "executables", "lfl_nodes"],
        capture_output=True,
        text=True,
        check=True,
    )
    exes = {line.split()[1] for line in out.stdout.splitlines()}
    assert {"learner", "observer", "observer_policy"} <= exes
    bad = subprocess.run(
        [str(ROOT / "scripts/ros2"), "run", "lfl_nodes", "no_such_exe"], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "No executable found" in bad.stderr


def test_core_never_imports_rclpy():
    core = ROOT / "lfl_nodes" / "lfl_nodes" / "core"
    imports = re.compile(r"^\s*(import|from)\s+(rclpy|lfl_msgs|lfl_nodes\.nodes)\b", re.M)
    files = list(core.rglob("*.py"))
    assert files
    for f in files:
        assert not imports.search(f.read_text()), f


def test_stable_baselines3_is_needed_only_to_observe_an_sb3_learner():
    """SB3 is the optional extra lfl_nodes[sb3]: the nodes, the core and the publishing API run
    without importing it (nodes/sb3.py alone does)."""
    mods = ["learner", "observer", "observer_policy", "observer_status", "publish", "bag_tools", "observer_train"]
    code = "; ".join(f"import lfl_nodes.nodes.{m}" for m in mods)
    code += "; import lfl_nodes.core.recovered_reward, sys; print('stable_baselines3' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stdout + out.stderr


def test_ruff_clean():
    out = subprocess.run(["ruff", "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_ros2_run_with_params_file_and_overrides(processes, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("learner:\n  ros__parameters:\n    learner: svi\n    improvements: 2\n    seed: 1\n"
                      "    wait_for_subscribers: 0\n")  # fmt: skip
    p = processes.start([str(ROOT / "scripts/ros2"), "run", "lfl_nodes", "learner", "--ros-args", "--params-file",
                         str(params), "-p", "seed:=7", "-p", "trajectory_length:=50"], "learner")  # fmt: skip
    assert processes.wait(p, timeout=60) == 0, processes.log(p)
    log = processes.log(p)
    assert "learner='svi'" in log and "improvements=2" in log and "seed=7" in log and "trajectory_length=50" in log
    assert "policy 2 (3/3)" in log and "done: 3 policies published" in log


def test_params_files_name_only_real_parameters():
    """Every key of every shipped params file is a parameter its node declares (a typo would
    otherwise be silently ignored by rclpy)."""
    import dataclasses

    import yaml

    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.core.gridworld_learners import GridLearnerConfig
    from lfl_nodes.core.ppo import PPOConfig
    from lfl_nodes.core.trex import TrexConfig
    from lfl_nodes.nodes.learner import LearnerNodeConfig
    from lfl_nodes.nodes.observer import ObserverNodeConfig
    from lfl_nodes.nodes.observer_policy import ObserverPolicyConfig

    def names(*classes, prefix=""):
        return {prefix + f.name for c in classes for f in dataclasses.fields(c)}

    declared = {
        "learner": names(LearnerNodeConfig, GridLearnerConfig, PPOConfig),
        "observer": names(ObserverNodeConfig, TabularAlgorithm1Config)
        | names(Algorithm1Config, prefix="neural_")
        | names(TrexConfig, prefix="trex_"),
        "observer_policy": names(ObserverPolicyConfig, PPOConfig),
    }
    files = sorted((ROOT / "lfl_nodes/config").glob("*.yaml"))
    assert len(files) >= 6
    for path in files:
        doc = yaml.safe_load(path.read_text())
        assert set(doc) == set(declared), path
        for node, section in doc.items():
            unknown = set(section["ros__parameters"]) - declared[node]
            assert not unknown, f"{path.name}: {node} has no parameters {sorted(unknown)}"
        _configs_accept_the_values(path, doc)


def _configs_accept_the_values(path, doc) -> None:
    """Every config a node builds from ``doc`` passes its own range checks (a shipped file never
    fails at start)."""
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.core.gridworld_learners import GridLearnerConfig
    from lfl_nodes.core.ppo import PPOConfig
    from lfl_nodes.core.trajectory import ChunkLimits
    from lfl_nodes.core.trex import TrexConfig
    from lfl_nodes.nodes.learner import LearnerNodeConfig
    from lfl_nodes.nodes.observer import ObserverNodeConfig
    from lfl_nodes.nodes.observer_policy import ObserverPolicyConfig
    from lfl_nodes.nodes.params import build_config

    values = {node: section["ros__parameters"] for node, section in doc.items()}
    mujoco = values["learner"].get("env_id", "gridworld") != "gridworld"
    configs = {"learner": [(LearnerNodeConfig, ""), (PPOConfig if mujoco else GridLearnerConfig, "")],
               "observer": [(TabularAlgorithm1Config, ""), (ChunkLimits, ""), (Algorithm1Config, "neural_"),
                            (TrexConfig, "trex_")],
               "observer_policy": [(ObserverPolicyConfig, ""), (PPOConfig, "")]}  # fmt: skip
    for node, classes in configs.items():
        for cls, prefix in classes:
            try:
                build_config(cls, values[node], prefix)
            except ValueError as e:
                raise AssertionError(f"{path.name}: {node}: {cls.__name__}: {e}") from None
    observer = {k: v for k, v in values["observer"].items() if k != "output_dir"}  # not made by a test
    build_config(ObserverNodeConfig, observer, output_dir=str(ROOT / "out"))
