"""scripts/demo: learner, observer and observer_policy as three OS processes, end to end.

The demo process only watches (LearnerProgress, RewardModel, ObserverProgress) and, when the
observer policy has acted on a model fitted on every learner policy, stops the nodes and writes
DIR/results.json and DIR/curves.png. Ctrl-C stops all three cleanly.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from lfl_msgs.msg import LearnerProgress, ObserverProgress, RewardModel
from lfl_nodes.bench.params import CONFIG_DIR, NODES
from lfl_nodes.core.evaluation import normalized_score
from lfl_nodes.core.provenance import git_commit, shown_path
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    LEARNER_PROGRESS_TOPIC,
    OBSERVER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
    apply_network_rule,
)
from lfl_nodes.nodes.demo_console import LogEcho, plot_curves, shutdown_verdict

DEFAULT_PARAMS = CONFIG_DIR / "demo_halfcheetah.yaml"


def executable(name: str) -> str:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(":"):
        p = Path(prefix) / "lib" / "lfl_nodes" / name
        if p.exists():
            return str(p)
    raise FileNotFoundError(f"executable {name} not found: source scripts/env.sh first")


def _scores(returns: dict[str, float], suffix: str) -> dict:
    """results.json's scores of one mode: each return and its normalised value (0 = the learner's first
    observed policy, 1 = its last); None where not measured or the learner did not change. The
    observer's normalised score keeps the historical key ``normalized``."""
    val = {k: v if math.isfinite(v) else None for k, v in returns.items()}
    out = {f"{k}{suffix}": v for k, v in val.items()}
    lo, hi = val["learner_first"], val["learner_last"]
    for k, v in val.items():
        key = f"normalized{suffix}" if k == "observer" else f"{k}_normalized{suffix}"
        out[key] = normalized_score(v, lo, hi) if None not in (v, lo, hi) and hi != lo else None
    return out


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}" if abs(v) < 1e4 else f"{v:.4g}"


def ros_params(**kv) -> list[str]:
    out = []
    for k, v in kv.items():
        out += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    return out


def experiment(params_file: Path, sets: dict[str, dict]) -> dict:
    """What the demo needs to know of the run the params file defines (with ``sets`` applied, as the
    nodes will see them): env, observed policies, observer updates."""
    from lfl_nodes.nodes.params import params_section

    sec = {n: {**params_section(params_file, n), **sets.get(n, {})} for n in NODES}
    env = sec["learner"].get("env_id", "gridworld")
    if env == "gridworld":
        return {"env": env, "grid": True, "learner": sec["learner"].get("learner", "spi"), "sections": sec}
    n, start, every = (int(sec["learner"].get(k, d)) for k, d in (("num_updates", 1), ("publish_from", 0),
                                                                   ("publish_every", 1)))  # fmt: skip
    observed = list(range(start, n, every))
    if not observed:
        raise ValueError(f"{params_file}: the learner publishes no policy (num_updates {n}, publish_from {start})")
    learner = "sb3" if sec["learner"].get("backend", "lfl") == "sb3" else "ppo"
    return {"env": env, "grid": False, "learner": learner, "observed": observed,
            "observer_updates": int(sec["observer_policy"].get("num_updates", 1)), "sections": sec}  # fmt: skip


def parse_sets(items: list[str]) -> dict[str, dict]:
    """["observer_policy.num_updates=5"] -> {"observer_policy": {"num_updates": 5}}."""
    from lfl_nodes.nodes.params import parse_sets as parse

    return parse(items, NODES + ("bag_record",))


class Watcher:
    """Collects the progress topics in the demo process."""

    def __init__(self):
        self.node = rclpy.create_node("lfl_demo")
        self.learner: dict[int, LearnerProgress] = {}
        self.models: dict[int, RewardModel] = {}
        self.observer: list[ObserverProgress] = []
        self.node.create_subscription(LearnerProgress, LEARNER_PROGRESS_TOPIC, self._on_learner, PROGRESS_QOS)
        self.node.create_subscription(RewardModel, REWARD_MODEL_TOPIC, self._on_model, LATCHED_QOS)
        self.node.create_subscription(ObserverProgress, OBSERVER_PROGRESS_TOPIC, self.observer.append, PROGRESS_QOS)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def _on_learner(self, m: LearnerProgress):
        self.learner[m.policy_index] = m

    def _on_model(self, m: RewardModel):
        # Keep only what the summary needs; the weights stay with the observer's checkpoints.
        self.models[m.version] = RewardModel(version=m.version, policy_indices=m.policy_indices, run_id=m.run_id)

    def spin(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))
            except RCLError:
                if rclpy.ok():
                    raise
                raise KeyboardInterrupt from None  # SIGINT shut the context down before its interrupt came

    def final_progress(self, min_update: int = 0) -> ObserverProgress | None:
        """The observer's progress on a model fitted on every observed learner policy (and, for
        MuJoCo, after at least ``min_update`` of its own PPO updates)."""
        if not self.learner:
            return None
        last_policy = max(self.learner)
        for p in reversed(self.observer):
            model = self.models.get(p.reward_model_version)
            if model is not None and last_policy in model.policy_indices and p.update_index >= min_update:
                return p
        return None

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def wait_interrupting(p: subprocess.Popen, timeout: float, every: float = 5.0) -> bool:
    """Wait up to ``timeout`` s for ``p`` to exit, sending SIGINT again every ``every`` s. A node still
    importing when the first one came can lose it (seen in CI: the observer then spun on, deaf);
    a node already in its cleanup ignores the repeats (spin_node)."""
    end = time.monotonic() + timeout
    while True:
        try:
            p.wait(timeout=max(0.0, min(every, end - time.monotonic())))
            return True
        except subprocess.TimeoutExpired:
            if time.monotonic() >= end:
                return False
            p.send_signal(signal.SIGINT)


def flag_sets(sets: list[str], learner: str = "ppo", seed: int | None = None) -> dict:
    """The command line's overrides of the params file: each --set, then --learner and --seed."""
    out = parse_sets(sets)
    if learner == "sb3":
        out.setdefault("learner", {})["backend"] = "sb3"
    if seed is not None:
        out.setdefault("learner", {})["seed"] = seed
        out.setdefault("observer_policy", {})["seed"] = seed + 1
    return out


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params-file", default=str(DEFAULT_PARAMS),
                    help="the run: a params file with learner, observer and observer_policy sections "
                         "(lfl_nodes/config/: demo_halfcheetah.yaml, demo_tiny.yaml, gridworld_<learner>.yaml, "
                         "mujoco_<env>.yaml)")  # fmt: skip
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NODE.PARAMETER=VALUE",
        help="override one node parameter of the file, e.g. observer_policy.num_updates=5 (repeatable)",
    )
    ap.add_argument("--seed", type=int, default=None,
                    help="the learner's seed (the observer policy's is seed + 1); default: the file's")  # fmt: skip
    ap.add_argument("--out", default="out/demo", help="output directory (results.json, curves.png, logs)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="give up after this many seconds")
    ap.add_argument("--record", default="", help="also record every lfl topic to this rosbag2 (MCAP) directory")
    ap.add_argument("--learner", choices=("ppo", "sb3"), default="ppo",
                    help="MuJoCo: ppo (this project's, the paper's settings) or sb3 (Stable-Baselines3's PPO with "
                         "SB3's defaults, one env: learner.backend=sb3)")  # fmt: skip
    return ap


def _stop(watcher: Watcher, procs: dict[str, subprocess.Popen], out: Path, code: int) -> int:
    """SIGINT to every node, then wait for each (its stacks and log end where it does not stop);
    ``code``, or 1 where a run that had gone well ends with a node that failed on shutdown."""
    # Leave the graph first: the nodes then never wait on a subscriber that no longer spins.
    watcher.close()
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name, p in procs.items():
        if not wait_interrupting(p, 30):
            print(f"warning: {name} did not stop within 30 s of SIGINT; its stacks (SIGUSR1) and log end:",
                  file=sys.stderr)  # fmt: skip
            p.send_signal(signal.SIGUSR1)  # spin_node registered faulthandler for it
            time.sleep(2)
            print("".join((out / f"{name}.log").read_text().splitlines(keepends=True)[-60:]), file=sys.stderr)
            print(f"warning: sending {name} SIGTERM", file=sys.stderr)
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        verdict = shutdown_verdict(p.returncode, (out / f"{name}.log").read_text())
        if verdict == "teardown_hung":  # after close(): what it owns is on disk
            print(f"warning: {name}'s DDS teardown hung after it closed; its watchdog ended it (stacks in "
                  f"{name}.log): nothing lost", file=sys.stderr)  # fmt: skip
        if code == 0 and verdict == "failed":
            tail = "".join((out / f"{name}.log").read_text().splitlines(keepends=True)[-5:])
            print(f"error: {name} exited with {p.returncode} on shutdown; its log ends:\n{tail}", file=sys.stderr)
            code = 1
    return code


def _report(watcher: Watcher, run: dict, args, demo_params: dict, out: Path, wall: float) -> None:
    """results.json, the curves and the console table of a run that ended well."""
    grid = run["grid"]
    final = watcher.final_progress(0 if grid else run["observer_updates"])
    ks = sorted(watcher.learner)
    first, last = watcher.learner[ks[0]], watcher.learner[ks[-1]]
    # A narrower std alone wins sampled returns: the mean action says whether the policy is better.
    # Each mode is normalised against the learner in the same mode (None: not measured, grid world).
    sampled = {"learner_first": first.return_mean, "learner_last": last.return_mean,
               "observer": final.return_mean, "bc": final.bc_return_mean}  # fmt: skip
    mean_action = {"learner_first": first.mean_action_return_mean, "learner_last": last.mean_action_return_mean,
                   "observer": final.mean_action_return_mean, "bc": final.bc_mean_action_return_mean}  # fmt: skip
    results = {
        "env": run["env"],
        "learner": run["learner"],
        **_scores(sampled, ""),
        **_scores(mean_action, "_mean_action"),
        "reward_model_version": final.reward_model_version,
        "observed_policies": len(ks),
        "wall_seconds": wall,
        "seed": run["sections"]["learner"].get("seed", 0),
        "params_file": shown_path(args.params_file),
        "config": {n: {**run["sections"][n], **demo_params[n]} for n in NODES},  # as run: file, --set, the demo's
        "run_params": demo_params,  # what of config the demo set for this run (paths, waits)
        "commit": git_commit(),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    fits = out / "observer" / "metrics" / "algorithm1.csv"
    if fits.exists():  # every run's metrics in one place
        (out / "metrics").mkdir(exist_ok=True)
        shutil.copy(fits, out / "metrics" / "algorithm1.csv")
    plot_curves(watcher, out / "curves.png", f"LfL on {run['env']} ({run['learner']} learner)", grid)
    rclpy.try_shutdown()
    names = {"learner_first": "learner, first observed policy", "learner_last": "learner, last observed policy",
             "observer": "observer (LfL)", "bc": "behaviour cloning"}  # fmt: skip
    heads = ("true score", "normalised") + (() if grid else ("mean action", "normalised"))
    print("\n" + " " * 34 + "".join(f"{h:>12s}" for h in heads))
    for k, name in names.items():
        cells = [results[k], results["normalized" if k == "observer" else f"{k}_normalized"]]
        if not grid:
            cells += [results[f"{k}_mean_action"], results["normalized_mean_action" if k == "observer"
                                                            else f"{k}_normalized_mean_action"]]  # fmt: skip
        print(f"{name:34s}" + "".join(f"{_cell(v):>12s}" for v in cells))
    print(f"\nresults: {out / 'results.json'}, plot: {out / 'curves.png'}; total time {wall:.1f} s")


def _watch(watcher: Watcher, procs: dict[str, subprocess.Popen], run: dict, out: Path, timeout: float,
           t0: float) -> int:  # fmt: skip
    """Echo the nodes' progress until the final result is in and the learner has exited (0), or a
    node failed or ``timeout`` passed (1)."""
    grid = run["grid"]
    shown = set()
    echo = LogEcho({name: out / f"{name}.log" for name in procs})
    while True:
        watcher.spin(0.2)
        echo.poll()
        for k in sorted(set(watcher.learner) - shown):
            p = watcher.learner[k]
            print(f"  learner policy {k:3d}: score {p.return_mean:8.3f}  ({p.env_steps} env steps)", flush=True)
            shown.add(k)
        done = watcher.final_progress(0 if grid else run["observer_updates"])
        learner_exited = procs["learner"].poll() is not None
        if learner_exited and procs["learner"].returncode != 0:
            print(f"error: learner exited with {procs['learner'].returncode}, see its log", file=sys.stderr)
            return 1
        if learner_exited and done is not None:
            return 0
        failed = [name for name in ("observer", "observer_policy") if procs[name].poll() is not None]
        for name in failed:
            print(f"error: {name} exited with {procs[name].returncode}, see its log", file=sys.stderr)
        if failed:
            return 1
        if time.monotonic() - t0 > timeout:
            print(f"error: no final result after {timeout:.0f} s (seen: learner policies "
                  f"{sorted(watcher.learner)}, model versions {sorted(watcher.models)}, observer progress on "
                  f"{[p.reward_model_version for p in watcher.observer]}; publishers: "
                  f"{watcher.node.count_publishers(OBSERVER_PROGRESS_TOPIC)} observer progress, "
                  f"{watcher.node.count_publishers(REWARD_MODEL_TOPIC)} reward model)",
                  file=sys.stderr)  # fmt: skip
            return 1


def _refuse_outputs(args, out: Path) -> str | None:
    """Why the demo must not write where it was asked to, or None."""
    if (out / "observer").exists():
        return f"{out / 'observer'} exists; choose a new --out (the observer would resume it)"
    if args.record and Path(args.record).exists():
        return f"--record {args.record} exists (a bag is never overwritten)"
    return None


def _node_specs(args, sets: dict, out: Path) -> tuple[dict[str, list[str]], dict]:
    """Each node's command-line parameters, and the demo's own settings of them (its output paths,
    and how many watchers to wait for)."""
    watchers = 2 if args.record else 1
    # Watchers (this process, and the recorder) must match before progress is published: progress
    # is volatile (docs/ARCHITECTURE.md, late joiners).
    demo_params = {
        "observer": {"output_dir": str(out / "observer")},
        "observer_policy": {"wait_for_progress_subscribers": watchers, "metrics_dir": str(out / "metrics")},
        "learner": {"wait_for_progress_subscribers": watchers, "wait_for_subscribers": watchers,
                    "metrics_dir": str(out / "metrics")},
    }  # fmt: skip
    specs = {n: ["--params-file", args.params_file] + ros_params(**{**sets.get(n, {}), **demo_params[n]})
             for n in ("observer", "observer_policy", "learner")}  # fmt: skip
    if args.record:
        specs = {"bag_record": ros_params(**{**sets.get("bag_record", {}), "output": args.record}), **specs}
    return specs, demo_params


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    apply_network_rule()  # localhost discovery, the project's DDS profile
    from lfl_nodes.nodes.params import ParamsFileError

    try:
        sets = flag_sets(args.set, args.learner, args.seed)
        run = experiment(Path(args.params_file), sets)
    except (ParamsFileError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if refusal := _refuse_outputs(args, out):
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    rclpy.init(args=[])
    watcher = Watcher()
    procs: dict[str, subprocess.Popen] = {}
    specs, demo_params = _node_specs(args, sets, out)
    code = 0
    try:
        for name, params in specs.items():
            log = open(out / f"{name}.log", "w")
            procs[name] = subprocess.Popen(
                [executable(name), "--ros-args", *params], stdout=log, stderr=subprocess.STDOUT
            )
            print(f"started {name:16s} pid {procs[name].pid:6d}  log {out / (name + '.log')}", flush=True)
        if not run["grid"]:
            obs = run["observed"]
            print(f"{run['env']}: the learner trains policies 0..{obs[0] - 1} unobserved (each update echoed below), "
                  f"then publishes {len(obs)} ({obs[0]}..{obs[-1]}); the observer fits when its params file says "
                  f"(fit_every), the observer policy trains {run['observer_updates']} updates on each model",
                  flush=True)  # fmt: skip
        code = _watch(watcher, procs, run, out, args.timeout, t0)
    except (KeyboardInterrupt, ExternalShutdownException):
        # rclpy's SIGINT handler shuts the context down first; spin_once can then raise before the
        # KeyboardInterrupt arrives (seen on a loaded machine).
        print("\ninterrupted: stopping the nodes", file=sys.stderr)
        code = 130
    finally:
        code = _stop(watcher, procs, out, code)
    if code:
        rclpy.try_shutdown()
        return code

    _report(watcher, run, args, demo_params, out, time.monotonic() - t0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
