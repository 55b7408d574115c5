"""Node parameters from config dataclasses: help text, read-only, and clear refusals of bad values."""

import os
import subprocess
import sys
import time

import pytest

ENTRY = {"learner": "lfl_nodes.nodes.learner", "observer": "lfl_nodes.nodes.observer",
         "observer_policy": "lfl_nodes.nodes.observer_policy"}  # fmt: skip


def run_node(name, *args, env=None, timeout=60):
    code = f"from {ENTRY[name]} import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "LFL_SHUTDOWN_GRACE_S": "5", **(env or {})})  # fmt: skip


def test_help_lists_every_parameter_with_its_fields_comment():
    r = run_node("observer", "--help", "--ros-args", "-p", "env_id:=HalfCheetah-v5")
    assert r.returncode == 0, r.stderr
    assert "fit_every (integer, 1): fit after this many newly completed policies" in r.stdout
    assert "neural_batch_pairs (integer, 2048): Pairs per observed policy in one Adam step" in r.stdout
    assert "policy_prior (double, 0.1): Dirichlet pseudo-count" in r.stdout
    r = run_node("learner", "--help", "--ros-args", "-p", "env_id:=HalfCheetah-v5")
    assert r.returncode == 0 and "publish_envs (string, '')" in r.stdout and "num_envs (integer, 32)" in r.stdout


def test_help_reads_no_output_dir_starts_no_run_and_lists_the_backend_parameters(tmp_path):
    """--help only lists: the observer does not restore (or quarantine) what its output_dir holds,
    the learner starts no run, the MuJoCo observer_policy lists its PPO parameters."""
    bad = tmp_path / "out" / "checkpoints" / "reward_v0001.json"
    bad.parent.mkdir(parents=True)
    bad.write_text("{not json")
    r = run_node("observer", "--help", "--ros-args", "-p", f"output_dir:={tmp_path / 'out'}")
    assert r.returncode == 0 and "observer parameters" in r.stdout, r.stderr
    assert bad.read_text() == "{not json" and not (tmp_path / "out" / "quarantine").exists()
    assert "observing" not in r.stdout + r.stderr
    r = run_node("learner", "--help", "--ros-args", "-p", "env_id:=HalfCheetah-v5")
    assert r.returncode == 0 and "num_envs (integer, 32)" in r.stdout and "run HalfCheetah" not in r.stdout + r.stderr
    r = run_node("observer_policy", "--help", "--ros-args", "-p", "env_id:=HalfCheetah-v5")
    assert r.returncode == 0 and "num_updates (integer, 30)" in r.stdout and "policy_dir (string, '')" in r.stdout
    assert "waiting for reward models" not in r.stdout + r.stderr


@pytest.mark.parametrize("main, param", [("replay_main", "bag (string, '')"), ("record_main", "flush_period")])
def test_the_bag_nodes_help_lists_their_parameters_and_does_nothing_else(main, param, tmp_path):
    """bag_replay's ``bag`` is required; --help still lists every parameter instead of the refusal,
    and bag_record's --help creates no bag (its default output, out/bag, is left alone)."""
    code = f"from lfl_nodes.nodes.bag_tools import {main}; {main}()"
    r = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path, env={**os.environ, "LFL_SHUTDOWN_GRACE_S": "5"})  # fmt: skip
    assert r.returncode == 0 and "error" not in r.stderr, r.stderr
    assert "parameters (--ros-args" in r.stdout and param in r.stdout, r.stdout
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "node, params, problem",
    [
        ("observer", ["fit_evry:=3"], "observer has no parameter(s) fit_evry"),
        ("observer", ["fit_every:=abc"], "parameter fit_every: expected a int (default 1), got 'abc'"),
        ("observer", ["fit_period_s:=-1.0"], "fit_period_s must be in [0, "),
        ("observer", ["env_id:=HalfCheetah-v5", "neural_alpha_m:=-1.0"], "alpha_m must be > 0"),
        ("learner", ["chunk_steps:=0"], "chunk_steps must be >= 1"),
        ("learner", ["env_id:=HalfCheetah-v5", "num_updates:=5", "anneal_updates:=3"], "anneal_updates must be 0"),
        ("observer_policy", ["env_id:=HalfCheetah-v5", "device:=tpu"], "device must be auto, cpu or cuda"),
        ("observer_policy", ["eval_every:=-1"], "eval_every and wait_for_progress_subscribers must be >= 0"),
        ("learner", ["q_lr:=2.0"], "q_lr and svi_step must be in (0, 1]"),
        ("learner", ["learner:=bogus"], "learner must be one of ('spi', 'svi', 'qlearning', 'random'), got 'bogus'"),
        ("learner", ["env_id:=NoSuch-v0"], "env_id 'NoSuch-v0' is neither gridworld nor a registered Gymnasium env"),
        ("learner", ["env_id:=HalfCheetah-v5", "backend:=bogus"], "backend must be lfl or sb3, got 'bogus'"),
        ("observer", ["env_id:=HalfCheeta-v5"], "env_id 'HalfCheeta-v5' is neither gridworld nor a registered"),
        ("observer_policy", ["env_id:=NoSuch-v0"], "env_id 'NoSuch-v0' is neither gridworld nor a registered"),
        ("learner", ["env_id:=HalfCheetah-v5", "learning_rate:=-1.0"], "learning_rate must be > 0, got -1.0"),
        ("observer_policy", ["env_id:=HalfCheetah-v5", "gamma:=5.0"], "gamma must be in [0, 1], got 5.0"),
        ("observer", ["env_id:=HalfCheetah-v5", "neural_entropy_coef:=-0.1"], "entropy_coef must be >= 0"),
        ("learner", ["wait_for_subscribers:=-1"], "wait_for_subscribers must be >= 0, got -1"),
        ("observer", ["max_states:=0"], "max_states must be >= 1, got 0"),
        ("observer", ["window:=1"], "window must be 0 (all) or >= 2, got 1"),
        ("observer", ["window:=3", "min_policies:=4"], "min_policies must be <= window, got 4 > 3"),
        ("observer", ["run_id:=.hidden"], "run_id: '.hidden' is not a usable run id"),
    ],
)
def test_bad_parameters_are_refused_with_a_message_not_a_traceback(node, params, problem, tmp_path):
    args = ["--ros-args", "-p", f"output_dir:={tmp_path / 'o'}"] if node == "observer" else ["--ros-args"]
    for p in params:
        args += ["-p", p]
    r = run_node(node, *args)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert r.returncode == 2 and len(errors) == 1 and problem in errors[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


def _configs():
    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.algorithm1_tabular import TabularAlgorithm1Config
    from lfl_nodes.core.gridworld_learners import GridLearnerConfig
    from lfl_nodes.core.ppo import PPOConfig
    from lfl_nodes.core.trex import TrexConfig
    from lfl_nodes.nodes.bag_tools import RecorderConfig, ReplayConfig
    from lfl_nodes.nodes.learner import LearnerNodeConfig
    from lfl_nodes.nodes.observer import ObserverNodeConfig
    from lfl_nodes.nodes.observer_policy import ObserverPolicyConfig

    return {"RecorderConfig": RecorderConfig, "ReplayConfig": ReplayConfig,
            "PPOConfig": PPOConfig, "Algorithm1Config": Algorithm1Config, "TrexConfig": TrexConfig,
            "TabularAlgorithm1Config": TabularAlgorithm1Config, "GridLearnerConfig": GridLearnerConfig,
            "LearnerNodeConfig": LearnerNodeConfig, "ObserverNodeConfig": ObserverNodeConfig,
            "ObserverPolicyConfig": ObserverPolicyConfig}  # fmt: skip


NAN = float("nan")


@pytest.mark.parametrize("config, field, value", [
    *[("PPOConfig", f, v) for f in ("learning_rate", "clip_coef", "max_grad_norm", "clip_obs")
      for v in (0.0, -1.0, NAN)],
    *[("PPOConfig", f, v) for f in ("gamma", "gae_lambda") for v in (-0.1, 5.0, NAN)],
    *[("PPOConfig", f, -1.0) for f in ("vf_coef", "ent_coef")],
    ("PPOConfig", "torch_threads", -1), ("PPOConfig", "seed", -1),
    ("PPOConfig", "record_env", -2), ("PPOConfig", "record_env", 32),  # 32 envs: 0..31, or -1
    ("Algorithm1Config", "entropy_coef", -0.01), ("Algorithm1Config", "entropy_coef", NAN),
    ("Algorithm1Config", "clone_window", -1), ("Algorithm1Config", "absorbing_quantile", 1.5),
    ("Algorithm1Config", "seed", -1), ("TrexConfig", "seed", -1), ("TrexConfig", "absorbing_quantile", NAN),
    *[(c, f, NAN) for c in ("Algorithm1Config", "TrexConfig") for f in ("learning_rate", "clip_obs")],
    ("TrexConfig", "weight_decay", NAN), ("Algorithm1Config", "policy_hidden", 4097),
    ("Algorithm1Config", "state_head", 4097), ("TrexConfig", "hidden", 4097), ("TrexConfig", "ensemble", 65),
    ("TabularAlgorithm1Config", "policy_prior", NAN), ("GridLearnerConfig", "seed", -1),
    ("GridLearnerConfig", "q_init", float("inf")),
    ("LearnerNodeConfig", "wait_for_subscribers", -1), ("LearnerNodeConfig", "wait_for_progress_subscribers", -1),
    ("LearnerNodeConfig", "eval_seed", -1), ("LearnerNodeConfig", "period_s", NAN),
    ("ObserverNodeConfig", "fit_period_s", NAN), ("ObserverNodeConfig", "fit_period_s", float("inf")),
    ("ObserverPolicyConfig", "eval_seed", -1), ("RecorderConfig", "flush_period", NAN),
    ("RecorderConfig", "flush_period", float("inf")), ("ReplayConfig", "rate", NAN),
    ("ReplayConfig", "stop_policy", -2),
    ("ObserverNodeConfig", "window", 1), ("ObserverNodeConfig", "run_id", "a/b"),
    # inf is outside every range too, where a bound is missing on that side included
    ("LearnerNodeConfig", "period_s", float("inf")), ("Algorithm1Config", "absorbing_quantile", float("-inf")),
    ("Algorithm1Config", "beta_m", float("inf")), ("TabularAlgorithm1Config", "reward_ridge", float("inf")),
])  # fmt: skip
def test_every_numeric_parameter_has_its_range_checked(config, field, value):
    """Each config refuses a value out of its field's range (NaN included) in __post_init__, naming
    the field: a node refuses it at start (exit 2) instead of training on it."""
    cls = _configs()[config]
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})
    cls()  # the defaults pass


def test_the_observer_refuses_a_window_no_fit_could_use():
    """A window of one policy has no improvement in it, and min_policies above the window is never
    reached: both would leave an observer that never fits, so both are refused at start."""
    from lfl_nodes.nodes.observer import ObserverNodeConfig

    with pytest.raises(ValueError, match="min_policies must be <= window, got 6 > 5"):
        ObserverNodeConfig(window=5, min_policies=6)
    for ok in ({"window": 2}, {"window": 5, "min_policies": 5}, {"window": 0, "min_policies": 9}, {"run_id": "run-1"}):
        ObserverNodeConfig(**ok)


def test_check_range_refuses_nan_and_inf_on_either_side():
    from types import SimpleNamespace

    from lfl_nodes.core.config_help import check_range

    for v in (float("nan"), float("inf"), float("-inf")):
        for bounds in ({"low": 0}, {"high": 1}, {"above": 0}, {"low": -1, "high": 1}):
            with pytest.raises(ValueError, match=f"x must be .*, got {v}"):
                check_range(SimpleNamespace(x=v), "x", **bounds)
    check_range(SimpleNamespace(x=10**400, y=1e308), "x y", 0)  # large but finite (an int past float's range too)


@pytest.mark.parametrize("node", ["learner", "observer", "observer_policy"])
@pytest.mark.parametrize(
    "content, problem",
    [
        (None, "params file not found"),
        ("observer: [\n", "cannot read params file"),
        ("just some text\n", "not a params file"),
        ("someone_else:\n  ros__parameters:\n    seed: 1\n", "no '{node}' (or '/**') section"),
    ],
    ids=["missing", "not_yaml", "not_params", "other_node"],
)
def test_a_bad_params_file_is_refused_naming_it(node, content, problem, tmp_path):
    """A params file that is missing, not YAML, no params file or without the node's section: one
    error line naming the file, exit 2, before the node does anything (rcl printed a traceback for
    the first two and silently applied nothing for the last two)."""
    f = tmp_path / "params.yaml"
    if content is not None:
        f.write_text(content)
    r = run_node(node, "--ros-args", "--params-file", str(f), "-p", f"output_dir:={tmp_path / 'o'}")
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert r.returncode == 2 and len(errors) == 1, r.stderr
    assert errors[0].startswith(f"error: {f}: ") and problem.format(node=node) in errors[0], errors
    assert "Traceback" not in r.stderr and "[ERROR]" not in r.stderr and not (tmp_path / "o").exists()


def test_an_output_dir_that_is_a_file_is_refused_at_start(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = run_node("observer", "--ros-args", "-p", f"output_dir:={f}")
    assert r.returncode == 2 and "exists and is not a directory" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("where", ["under_a_file", "read_only_dir"])
def test_an_output_dir_that_cannot_be_written_is_refused_at_start(tmp_path, where):
    """An output_dir the observer cannot create or write a file in: one line, exit 2, at start (not a
    crash at the first chunk), and the probe leaves nothing behind."""
    if where == "under_a_file":  # a path no one can make a directory of, root included
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "observer"
    else:
        if os.geteuid() == 0:
            pytest.skip("root writes into a 0o500 directory: the under_a_file case covers root")
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        out = ro / "observer"
    try:
        r = run_node("observer", "--ros-args", "-p", f"output_dir:={out}")
    finally:
        if where == "read_only_dir":
            ro.chmod(0o700)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert r.returncode == 2 and len(errors) == 1 and f"output_dir {out} is not writable" in errors[0], r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_parameters_are_read_only_and_described(graph, tmp_path):
    from rclpy.parameter import Parameter

    from lfl_nodes.nodes.common import overrides
    from lfl_nodes.nodes.observer import ObserverNode

    node = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(output_dir=str(tmp_path))))
    assert node.describe_parameter("window").description == (
        "fit on the last W complete policies (0 = all); only these are kept in memory"
    )
    result = node.set_parameters([Parameter("fit_every", value=5)])[0]
    assert not result.successful and node.get_parameter("fit_every").value == 1


def test_an_inherited_subnet_discovery_range_is_overridden(tmp_path):
    """Every node process runs with LOCALHOST discovery whatever it inherits; other hosts only as
    named unicast peers (LFL_PEERS -> ROS_STATIC_PEERS)."""
    code = ("import os, rclpy\nfrom lfl_nodes.nodes.common import spin_node\n"
            "class N(rclpy.node.Node):\n"
            "    def __init__(self):\n        super().__init__('probe'); self.done = True\n"
            "        print('range', os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'], os.environ.get('ROS_STATIC_PEERS'),"
            " flush=True)\n"
            "import rclpy.node\nspin_node(N, ['probe'])\n")  # fmt: skip
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "LFL_SHUTDOWN_GRACE_S": "5"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert "range LOCALHOST None" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**env, "LFL_PEERS": "10.0.0.2;10.0.0.3"})  # fmt: skip
    assert "range LOCALHOST 10.0.0.2;10.0.0.3" in r.stdout, r.stdout + r.stderr


def _console_scripts() -> list[tuple[str, str, str]]:
    """(name, module, function) of every console_scripts entry point of lfl_nodes' setup.py."""
    import ast
    import re

    from conftest import ROOT

    tree = ast.parse((ROOT / "lfl_nodes" / "setup.py").read_text())
    setup = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    entry_points = ast.literal_eval(next(k.value for k in setup.keywords if k.arg == "entry_points"))
    return [re.fullmatch(r"(\w+) = ([\w.]+):(\w+)", e).groups() for e in entry_points["console_scripts"]]


@pytest.mark.parametrize("name, module, function", _console_scripts(), ids=[e[0] for e in _console_scripts()])
def test_every_entry_point_overrides_an_inherited_subnet_discovery_range(name, module, function):
    """Each console script (observer_status and the offline tools included) runs with LOCALHOST
    discovery whatever it inherits: the range is read where the script would start DDS (rclpy.init,
    replaced here so that no participant is made) or, for a tool that never does, as it exits."""
    code = ("import atexit, os, rclpy\n"
            "def report(*args, **kwargs):\n"
            "    print('range', os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'], flush=True)\n"
            "    os._exit(0)\n"
            "rclpy.init = report\n"
            "atexit.register(report)\n"
            f"from {module} import {function}\n{function}()\n")  # fmt: skip
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "LFL_SHUTDOWN_GRACE_S": "5"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.stdout.splitlines()[-1:] == ["range LOCALHOST"], (name, r.stdout, r.stderr)


def test_a_killed_observer_stops_counting_as_a_subscriber_within_the_projects_lease(graph, processes, tmp_path):
    """A node process loads the project's Fast DDS profile (5 s participant lease) even when it
    inherits none, so a publisher stops counting a killed reader within seconds (Fast DDS's default
    lease is 20 s: a publisher started meanwhile would wait on it). The bound is DDS's protocol
    timer, not a speed."""
    import rclpy

    from lfl_nodes.nodes.common import TRAJECTORY_TOPIC

    for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        processes.env.pop(var, None)
    observer = processes.start([sys.executable, "-c", "from lfl_nodes.nodes.observer import main; main()",
                                "--ros-args", "-p", f"output_dir:={tmp_path / 'o'}"], "observer")  # fmt: skip
    probe = graph.add(rclpy.create_node("probe", context=graph.context))
    graph.wait_for(lambda: probe.count_subscribers(TRAJECTORY_TOPIC) == 1, 60, "the observer's subscription")
    observer.kill()
    killed_at = time.monotonic()
    graph.wait_for(lambda: probe.count_subscribers(TRAJECTORY_TOPIC) == 0, 60, "the killed reader to expire")
    assert time.monotonic() - killed_at < 12, "the reader outlived the project's 5 s lease"


def test_bag_observer_flags_are_spelt_like_the_parameters_with_their_help():
    r = subprocess.run([sys.executable, "-c", "from lfl_nodes.nodes.bag_observer import main; main()", "--help"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0
    assert "--neural-policy-steps" in r.stdout and "--neural_policy" not in r.stdout
    text = " ".join(r.stdout.split())
    assert "the paper's text (its code: 3000)" in text
    from lfl_nodes.core.config_help import field_help
    from lfl_nodes.nodes.observer import ObserverNodeConfig

    node_help = field_help(ObserverNodeConfig)  # the node's flags take their help from its config's fields
    assert all(" ".join(node_help[k].split()) in text for k in ("window", "min_policies", "env_id", "algorithm"))


def test_bag_tools_fail_with_a_message(tmp_path):
    existing = tmp_path / "bag"
    existing.mkdir()
    code = "from lfl_nodes.nodes.bag_tools import record_main; record_main()"
    r = subprocess.run([sys.executable, "-c", code, "--ros-args", "-p", f"output:={existing}"], capture_output=True,
                       text=True, timeout=60, env={**os.environ, "LFL_SHUTDOWN_GRACE_S": "5"})  # fmt: skip
    assert r.returncode == 2 and "error:" in r.stderr and "exists" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-c", code, "--ros-args", "-p", f"output:={tmp_path / 'b2'}", "-p",
                        "storage:=zip"], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "storage" in r.stderr and "Traceback" not in r.stderr
