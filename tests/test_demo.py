"""scripts/demo's pipeline as separate OS processes (grid world): the output contract holds."""

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lfl_nodes.core.policy_file import read_policy

CONFIG = Path(__file__).resolve().parents[1] / "lfl_nodes" / "config"
KEYS = {"env", "learner_first", "learner_last", "observer", "bc", "normalized", "wall_seconds"}


@pytest.mark.slow
@pytest.mark.parametrize("learner", ["spi", "random"])
def test_demo_gridworld_processes(processes, tmp_path, learner):
    out = tmp_path / "demo"
    params = str(CONFIG / f"gridworld_{learner}.yaml")
    p = processes.start([sys.executable, "-m", "lfl_nodes.nodes.demo", "--params-file", params, "--out", str(out),
                         "--timeout", "120"], "demo")  # fmt: skip
    assert processes.wait(p, timeout=180) == 0, processes.log(p)
    results = json.loads((out / "results.json").read_text())
    assert KEYS <= set(results) and results["env"] == "gridworld" and results["observer_mean_action"] is None
    assert results["normalized_mean_action"] is None and results["learner_last_mean_action"] is None
    assert results["observer"] > results["learner_last"] and results["normalized"] > 1.0
    assert (out / "curves.png").stat().st_size > 10_000
    log = processes.log(p)
    assert "observer (LfL)" in log and "total time" in log
    for name in ("learner", "observer", "observer_policy"):
        assert (out / f"{name}.log").exists()
    assert list((out / "observer" / "checkpoints").glob("reward_v*.safetensors"))
    # The run says what it was (config, seed, commit) and leaves its metrics, as the MuJoCo demo does.
    assert results["config"]["learner"]["learner"] == learner and results["seed"] == 0 and results["commit"]
    assert results["params_file"] == f"lfl_nodes/config/gridworld_{learner}.yaml"
    assert results["config"]["observer"]["output_dir"] == str(out / "observer")  # as run, not as in the file
    metrics = {f.name: list(csv.DictReader(f.open())) for f in (out / "metrics").glob("*.csv")}
    (learner_rows,) = [rows for name, rows in metrics.items() if name.startswith("learner_gridworld-")]
    assert len(learner_rows) == results["observed_policies"]
    assert float(learner_rows[-1]["score"]) == pytest.approx(results["learner_last"], rel=1e-5)
    acted = metrics["observer_policy.csv"]  # a row per reward model acted on, the last one the result's
    assert int(acted[-1]["reward_model"]) == results["reward_model_version"]
    assert float(acted[-1]["score"]) == pytest.approx(results["observer"], rel=1e-5)
    assert len(metrics["algorithm1.csv"]) == results["reward_model_version"]  # a row per fit


def test_demo_refuses_to_resume_an_existing_output(tmp_path):
    (tmp_path / "observer").mkdir()
    r = subprocess.run([sys.executable, "-m", "lfl_nodes.nodes.demo", "--out", str(tmp_path)], capture_output=True,
                       text=True)  # fmt: skip
    assert r.returncode == 2 and "exists" in r.stderr


@pytest.mark.slow
def test_demo_gridworld_record(processes, tmp_path):
    from lfl_nodes.nodes.bag_io import LFL_TOPICS
    from lfl_nodes.nodes.bag_tools import bag_summary

    bag = tmp_path / "bag"
    grid = str(CONFIG / "gridworld_spi.yaml")
    p = processes.start([sys.executable, "-m", "lfl_nodes.nodes.demo", "--params-file", grid, "--out",
                         str(tmp_path / "demo"), "--record", str(bag), "--timeout", "120"], "demo")  # fmt: skip
    assert processes.wait(p, timeout=180) == 0, processes.log(p)
    assert (bag / "metadata.yaml").exists() and len(list(bag.glob("*.mcap"))) == 1
    topics = bag_summary(str(bag))["topics"]
    assert set(topics) == set(LFL_TOPICS) and topics["lfl/trajectory"] == 4


@pytest.mark.slow
def test_demo_mujoco_tiny_processes(processes, tmp_path):
    out = tmp_path / "demo"
    p = processes.start([sys.executable, "-m", "lfl_nodes.nodes.demo", "--params-file",
                         str(CONFIG / "demo_tiny.yaml"), "--out", str(out), "--timeout", "240"], "demo")  # fmt: skip
    assert processes.wait(p, timeout=300) == 0, processes.log(p)
    results = json.loads((out / "results.json").read_text())
    assert KEYS <= set(results) and results["env"] == "InvertedPendulum-v5" and results["learner"] == "ppo"
    assert results["observed_policies"] == 2 and all(results[k] > 0 for k in ("learner_first", "observer", "bc"))
    assert (out / "curves.png").exists() and list((out / "observer" / "checkpoints").glob("reward_v0001*"))
    # The run says what it was (config, seed, commit), echoes its progress and leaves its metrics.
    assert results["config"]["observer_policy"]["num_updates"] == 2 and results["seed"] == 0 and results["commit"]
    log = processes.log(p)
    # Both modes for every row, each normalised against the learner in the same mode.
    ma = {k: results[f"{k}_mean_action"] for k in ("learner_first", "learner_last", "observer", "bc")}
    assert all(v > 0 for v in ma.values()), ma
    lo, hi = ma["learner_first"], ma["learner_last"]
    assert results["normalized_mean_action"] == pytest.approx((ma["observer"] - lo) / (hi - lo))
    assert results["bc_normalized_mean_action"] == pytest.approx((ma["bc"] - lo) / (hi - lo))
    assert "mean action" in next(line for line in log.splitlines() if "true score" in line)  # console table
    assert "[observer] Algorithm 1 on 2 policies: consistency done in" in log
    assert re.search(r"^ *\d+\.\d s \[observer_policy\] observer update 2/2: true return", log, re.M)  # when seen
    assert "[observer_policy] observer update 2/2: true return" in log
    names = sorted(f.name for f in (out / "metrics").glob("*.csv"))
    assert names[0] == "algorithm1.csv" and names[1].startswith("learner_") and names[2] == "observer_policy.csv"


def test_the_command_lines_learner_and_seed_override_the_params_file():
    from lfl_nodes.nodes.demo import experiment, flag_sets

    sets = flag_sets(["observer_policy.num_updates=5"], "sb3", 3)
    assert sets == {"learner": {"backend": "sb3", "seed": 3}, "observer_policy": {"num_updates": 5, "seed": 4}}
    run = experiment(CONFIG / "demo_tiny.yaml", sets)
    assert run["learner"] == "sb3" and run["sections"]["learner"]["seed"] == 3
    assert flag_sets([]) == {} and experiment(CONFIG / "demo_tiny.yaml", {})["learner"] == "ppo"


def test_demo_ctrl_c_stops_every_node(processes, tmp_path):
    import re
    import signal
    import time

    out = tmp_path / "demo"
    p = processes.start([sys.executable, "-m", "lfl_nodes.nodes.demo", "--params-file",
                         str(CONFIG / "demo_tiny.yaml"), "--out", str(out), "--timeout", "240"], "demo")  # fmt: skip
    processes.wait_for_line(p, "started learner", timeout=120)
    end = time.monotonic() + 120
    while "run InvertedPendulum" not in (out / "learner.log").read_text():  # mid-run: the learner node is up
        assert time.monotonic() < end, (out / "learner.log").read_text()
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    assert processes.wait(p, timeout=120) == 130, processes.log(p)
    log = processes.log(p)
    assert "interrupted: stopping the nodes" in log and "did not stop" not in log
    pids = [int(x) for x in re.findall(r"pid\s+(\d+)", log)]
    assert len(pids) == 3
    for pid in pids:  # reaped by the demo: gone
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.slow
def test_bench_sb3_learner_writes_both_modes_and_resumes(processes, tmp_path):
    params = tmp_path / "sb3_tiny.yaml"
    params.write_text(
        (CONFIG / "demo_tiny.yaml")
        .read_text()
        .replace("    seed: 0\n", "    backend: sb3\n    seed: 0\n", 1)
        # an absorbing state: the clone_reward control reads the observer's stored trajectories for it
        .replace(
            "    neural_policy_model: drift\n", "    neural_policy_model: drift\n    neural_absorbing_quantile: 0.0\n"
        )
    )
    argv = [sys.executable, "-m", "lfl_nodes.bench.sb3_learner", "--params-file", str(params), "--seeds", "1",
            "--results-dir", str(tmp_path / "results"), "--work-dir", str(tmp_path / "work")]  # fmt: skip
    p = processes.start(argv, "bench")
    assert processes.wait(p, timeout=400) == 0, processes.log(p)
    data = json.loads((tmp_path / "results" / "sb3_learner.json").read_text())
    (run,) = data["runs"]
    assert run["env"] == "InvertedPendulum-v5" and run["seed"] == 0 and data["commit"]
    for k in ("learner_first", "learner_last", "observer", "bc"):  # the output contract, both modes
        assert run[k] > 0 and run[f"{k}_mean_action"] > 0, k
    lo, hi = run["learner_first_mean_action"], run["learner_last_mean_action"]
    assert run["normalized_mean_action"] == pytest.approx((run["observer_mean_action"] - lo) / (hi - lo))
    for arm in ("clone_reward", "zero_reward"):  # the controls, trained from the run's checkpoint
        c = run["arms"][arm]
        assert c["sampled"] > 0 and c["normalized_mean_action"] == pytest.approx((c["mean_action"] - lo) / (hi - lo))
        read_policy(tmp_path / "work" / "InvertedPendulum-v5" / "seed_0" / arm)  # the arm's policy, checked
    assert (tmp_path / "results" / "sb3_learner.png").stat().st_size > 10_000
    demo = tmp_path / "work" / "InvertedPendulum-v5" / "seed_0"  # the run is the demo's, with SB3 as its learner
    results = json.loads((demo / "results.json").read_text())
    assert results["learner"] == "sb3" and results["config"]["learner"]["backend"] == "sb3"
    assert results["observed_policies"] == 2 and "-sb3-" in (demo / "learner.log").read_text()
    assert (demo / "curves.png").exists()
    kept = tmp_path / "results" / "sb3_learner" / "InvertedPendulum-v5" / "metrics" / "seed_0"
    names = sorted(f.name for f in kept.glob("*.csv"))  # the run's metrics beside its result
    assert names[:2] == ["algorithm1.csv", "clone_reward.csv"] and names[2].startswith("learner_")
    assert names[3:] == ["observer_policy.csv", "zero_reward.csv"]
    # The same experiment again: loaded, not rerun.
    p = processes.start(argv, "bench_again")
    assert processes.wait(p, timeout=120) == 0, processes.log(p)
    assert "loaded from" in processes.log(p) and "running the three nodes" not in processes.log(p)
    assert "the controls" not in processes.log(p)


def test_the_console_echoes_each_reward_fits_progress_and_only_whole_lines(tmp_path, capsys):
    from lfl_nodes.nodes.demo_console import LogEcho

    log = tmp_path / "observer.log"
    log.write_text("[INFO] [1.5] [observer]: T-REX on 11 policies: preferences running, 3.0 s\n"
                   "[INFO] [1.6] [observer]: buffered policy 3\n"
                   "[INFO] [1.7] [observer]: Algorithm 1 on 11 policies: consistency done in 9.0 s\n"
                   "[ERROR] [1.8] [observer]: T-REX fail")  # fmt: skip
    echo = LogEcho({"observer": log})
    echo.poll()
    shown = capsys.readouterr().out.splitlines()
    assert [line.split("[observer] ")[1] for line in shown] == [
        "T-REX on 11 policies: preferences running, 3.0 s",
        "Algorithm 1 on 11 policies: consistency done in 9.0 s",
    ]
    with open(log, "a") as f:
        f.write("ed: ValueError: no pairs\n")  # the line being written when the last poll came
    echo.poll()
    assert capsys.readouterr().out.split("[observer] ")[1] == "T-REX failed: ValueError: no pairs\n"


def test_a_node_whose_dds_teardown_hung_after_it_closed_is_a_warning_not_a_failure():
    """spin_node's watchdog ends a node whose destroy_node hangs in DDS teardown (a loaded host) with
    exit code 1: after "closed" everything it owns is on disk, so the demo warns and goes on; a
    watchdog exit before the node closed, or any other code, still fails the run."""
    from lfl_nodes.nodes.demo_console import shutdown_verdict

    closed = "[lfl] observer: shutting down\n[lfl] observer: closed; destroying the node\nTimeout (0:00:25)!\n"
    assert shutdown_verdict(0, "") == shutdown_verdict(-2, "") == "ok"
    assert shutdown_verdict(1, closed) == "teardown_hung"
    assert shutdown_verdict(1, "[lfl] observer: shutting down\nTimeout (0:00:25)!\n") == "failed"  # close() hung
    assert shutdown_verdict(1, "Traceback (most recent call last):\n") == "failed"
    assert shutdown_verdict(2, closed) == "failed"


def test_a_node_that_lost_its_first_sigint_is_stopped_by_the_next():
    """A node still importing when the demo's Ctrl-C came can lose it (a library's bare except) and
    then spin on; the demo sends SIGINT again while it waits, and only a node deaf to all of them is
    reported as not stopping."""
    import signal

    from lfl_nodes.nodes.demo import wait_interrupting

    deaf_to_first = ("import signal, sys, time\n"
                     "seen = []\n"
                     "signal.signal(signal.SIGINT, lambda *a: sys.exit(130) if seen else seen.append(1))\n"
                     "print('ready', flush=True)\n"
                     "while True: time.sleep(0.05)\n")  # fmt: skip
    deaf = ("import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "print('ready', flush=True)\ntime.sleep(60)\n")  # fmt: skip
    for script, stops in ((deaf_to_first, True), (deaf, False)):
        p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() == "ready"
            p.send_signal(signal.SIGINT)
            assert wait_interrupting(p, 3, every=0.5) is stops
            assert (p.returncode == 130) if stops else (p.poll() is None)
        finally:
            p.kill()
            p.wait()
            p.stdout.close()
