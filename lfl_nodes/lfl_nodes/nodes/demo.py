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
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from lfl_msgs.msg import LearnerProgress, ObserverProgress, RewardModel
from lfl_nodes.core.evaluation import normalized_score
from lfl_nodes.nodes.common import (
    LATCHED_QOS,
    LEARNER_PROGRESS_TOPIC,
    OBSERVER_PROGRESS_TOPIC,
    PROGRESS_QOS,
    REWARD_MODEL_TOPIC,
)

# MuJoCo demo sizes. demo (the default): the paper's learner (32 envs x 2048 steps, observed updates
# 30..40 of HalfCheetah) and observer PPO for 20 updates (the paper: 30), about 15 minutes here;
# small: 8 envs, observer 15 updates (its learner is still too poor for LfL to beat); tiny: seconds,
# for tests. Algorithm 1 models the observed policies as one drift fit (Algorithm1Config.policy_model),
# whose last policy is the clone. The learner's
# lr / clip decay spans a 76-update run (anneal_updates; the authors' 5M env steps at the demo size) and
# it stops after update 40.
MUJOCO_SIZES = {
    "demo": {"ppo": {}, "learner_updates": 41, "anneal_updates": 76, "publish_from": 30, "observer_updates": 20,
             "eval_episodes": 10, "alg1": {"neural_policy_model": "drift"}},
    "small": {"ppo": {"num_envs": 8, "num_minibatches": 8}, "learner_updates": 41, "anneal_updates": 76,
              "publish_from": 30, "observer_updates": 15, "eval_episodes": 10,
              "alg1": {"neural_policy_model": "drift"}},
    "tiny": {"ppo": {"num_envs": 2, "num_steps": 256, "num_minibatches": 2}, "learner_updates": 3, "anneal_updates": 0,
             "publish_from": 1, "observer_updates": 2, "eval_episodes": 2,
             "alg1": {"neural_policy_steps": 30, "neural_reward_init_steps": 30, "neural_consistency_steps": 30,
                      "neural_policy_model": "drift"}},
}  # fmt: skip


def executable(name: str) -> str:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(":"):
        p = Path(prefix) / "lib" / "lfl_nodes" / name
        if p.exists():
            return str(p)
    raise FileNotFoundError(f"executable {name} not found: source scripts/env.sh first")


def _commit() -> str:
    """The checkout's commit, -dirty with uncommitted changes ("unknown" outside a git clone)."""
    root = Path(__file__).resolve().parents[2]
    run = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, cwd=root).stdout.strip()  # noqa: E731
    head = run("rev-parse", "--short", "HEAD")
    return (head + ("-dirty" if run("status", "--porcelain", "--untracked-files=no") else "")) if head else "unknown"


def ros_params(**kv) -> list[str]:
    out = []
    for k, v in kv.items():
        out += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    return out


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
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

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


def plot_curves(w: Watcher, path: Path, title: str, grid: bool = True) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    ks = sorted(w.learner)
    a.plot(ks, [w.learner[k].return_mean for k in ks], "o-", label="learner")
    a.set_xlabel("learner policy index (observed updates)")
    a.set_ylabel("true score")
    a.set_title("learner")
    xs = [p.reward_model_num_policies if grid else p.update_index for p in w.observer]
    ys = [p.return_mean for p in w.observer]
    bc = [p.bc_return_mean for p in w.observer]
    b.plot(xs, ys, "s-", color="C1", label="observer (LfL)")
    b.plot(xs, bc, "^--", color="C2", label="behaviour cloning of last policy")
    if ks:
        for ax in (a, b):
            ax.axhline(w.learner[ks[-1]].return_mean, color="C0", ls=":", label="learner, last observed")
    b.set_xlabel("learner policies the reward model was fitted on" if grid else "observer PPO updates")
    b.set_title("observer")
    for ax in (a, b):
        ax.legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="HalfCheetah-v5", help="a Gymnasium MuJoCo id, or gridworld (seconds)")
    ap.add_argument("--size", choices=sorted(MUJOCO_SIZES), default="demo", help="MuJoCo run size")
    ap.add_argument("--learner", default="spi", help="grid-world learner: spi | svi | qlearning | random")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/demo", help="output directory (results.json, curves.png, logs)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="give up after this many seconds")
    ap.add_argument("--record", default="", help="also record every lfl topic to this rosbag2 (MCAP) directory")
    args = ap.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    out = Path(args.out)
    if (out / "observer").exists():
        print(f"error: {out / 'observer'} exists; choose a new --out (the observer would resume it)", file=sys.stderr)
        return 2
    if args.record and Path(args.record).exists():
        print(f"error: --record {args.record} exists (a bag is never overwritten)", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    rclpy.init()
    watcher = Watcher()
    procs: dict[str, subprocess.Popen] = {}
    grid = args.env == "gridworld"
    m = MUJOCO_SIZES[args.size]
    published = m["learner_updates"] - m["publish_from"]
    specs = {
        "observer": ros_params(env_id=args.env, output_dir=str(out / "observer"))
        + ([] if grid else ros_params(fit_every=published, window=published, **m["alg1"])),
        # Watchers (this process, and the recorder) must match before progress is published:
        # transient-local history did not always reach late joiners here.
        "observer_policy": ros_params(env_id=args.env, wait_for_progress_subscribers=2 if args.record else 1)
        + (
            []
            if grid
            else ros_params(
                num_updates=m["observer_updates"],
                eval_every=5,
                eval_episodes=m["eval_episodes"],
                seed=args.seed + 1,
                **m["ppo"],
            )
        ),
        "learner": ros_params(
            env_id=args.env,
            learner=args.learner,
            seed=args.seed,
            wait_for_progress_subscribers=2 if args.record else 1,
            wait_for_subscribers=2 if args.record else 1,
        )
        + (
            []
            if grid
            else ros_params(
                num_updates=m["learner_updates"],
                anneal_updates=m["anneal_updates"],
                publish_from=m["publish_from"],
                eval_episodes=m["eval_episodes"],
                **m["ppo"],
            )
        ),
    }
    if args.record:
        specs = {"bag_record": ros_params(output=args.record), **specs}
    code = 0
    try:
        for name, params in specs.items():
            log = open(out / f"{name}.log", "w")
            procs[name] = subprocess.Popen(
                [executable(name), "--ros-args", *params], stdout=log, stderr=subprocess.STDOUT
            )
            print(f"started {name:16s} pid {procs[name].pid:6d}  log {out / (name + '.log')}", flush=True)
        if not grid:
            print(f"the learner trains policies 0..{m['publish_from'] - 1} unobserved (progress in its log), then "
                  f"publishes {published}; the observer fits once all are in", flush=True)  # fmt: skip
        shown = set()
        while True:
            watcher.spin(0.2)
            for k in sorted(set(watcher.learner) - shown):
                p = watcher.learner[k]
                print(f"  learner policy {k:3d}: score {p.return_mean:8.3f}  ({p.env_steps} env steps)", flush=True)
                shown.add(k)
            done = watcher.final_progress(0 if grid else m["observer_updates"])
            learner_exited = procs["learner"].poll() is not None
            if learner_exited and procs["learner"].returncode != 0:
                print(f"error: learner exited with {procs['learner'].returncode}, see its log", file=sys.stderr)
                code = 1
                break
            if learner_exited and done is not None:
                break
            for name in ("observer", "observer_policy"):
                if procs[name].poll() is not None:
                    print(f"error: {name} exited with {procs[name].returncode}, see its log", file=sys.stderr)
                    code = 1
            if code:
                break
            if time.monotonic() - t0 > args.timeout:
                print(f"error: no final result after {args.timeout:.0f} s (seen: learner policies "
                      f"{sorted(watcher.learner)}, model versions {sorted(watcher.models)}, observer progress on "
                      f"{[p.reward_model_version for p in watcher.observer]}; publishers: "
                      f"{watcher.node.count_publishers(OBSERVER_PROGRESS_TOPIC)} observer progress, "
                      f"{watcher.node.count_publishers(REWARD_MODEL_TOPIC)} reward model)",
                      file=sys.stderr)  # fmt: skip
                code = 1
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        # rclpy's SIGINT handler shuts the context down first; spin_once can then raise before the
        # KeyboardInterrupt arrives (seen on a loaded machine).
        print("\ninterrupted: stopping the nodes", file=sys.stderr)
        code = 130
    finally:
        # Leave the graph first: the nodes then never wait on a subscriber that no longer spins.
        watcher.close()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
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
            if p.returncode == 1 and "Timeout (" in (out / f"{name}.log").read_text():
                print(f"warning: {name}'s shutdown hung; its watchdog ended it (stacks in {name}.log)", file=sys.stderr)
            if code == 0 and p.returncode not in (0, -signal.SIGINT):
                tail = "".join((out / f"{name}.log").read_text().splitlines(keepends=True)[-5:])
                print(f"error: {name} exited with {p.returncode} on shutdown; its log ends:\n{tail}", file=sys.stderr)
                code = 1
    if code:
        rclpy.try_shutdown()
        return code

    final = watcher.final_progress(0 if grid else m["observer_updates"])
    ks = sorted(watcher.learner)
    first, last = watcher.learner[ks[0]].return_mean, watcher.learner[ks[-1]].return_mean
    wall = time.monotonic() - t0
    results = {
        "env": args.env,
        "learner": args.learner if grid else "ppo",
        "learner_first": first,
        "learner_last": last,
        "observer": final.return_mean,
        "bc": final.bc_return_mean,
        "normalized": normalized_score(final.return_mean, first, last),
        "bc_normalized": normalized_score(final.bc_return_mean, first, last) if math.isfinite(final.bc_return_mean)
        else None,
        "reward_model_version": final.reward_model_version,
        "observed_policies": len(ks),
        "wall_seconds": wall,
        "seed": args.seed,
        "size": None if grid else args.size,
        "config": None if grid else m,
        "commit": _commit(),
    }  # fmt: skip
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    plot_curves(watcher, out / "curves.png", f"LfL on {args.env} ({args.learner if grid else 'PPO'} learner)", grid)
    rclpy.try_shutdown()
    rows = [("learner, first observed policy", first), ("learner, last observed policy", last),
            ("observer (LfL)", final.return_mean), ("behaviour cloning", final.bc_return_mean)]  # fmt: skip
    print(f"\n{'':34s}{'true score':>12s}{'normalised':>12s}")
    for name, v in rows:
        print(f"{name:34s}{v:12.3f}{normalized_score(v, first, last):12.2f}")
    print(f"\nresults: {out / 'results.json'}, plot: {out / 'curves.png'}; total time {wall:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
