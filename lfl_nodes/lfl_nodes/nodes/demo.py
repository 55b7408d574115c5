"""scripts/demo: start the lfl nodes as separate OS processes and report what flowed.

Until the learners and Algorithm 1 are wired into the nodes, this runs the smallest end-to-end
thing: the (synthetic) learner publishes trajectories, the observer validates and buffers them.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy

from lfl_nodes.nodes.observer_status import format_status, query_status


def _exe(name: str) -> str:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(":"):
        p = Path(prefix) / "lib" / "lfl_nodes" / name
        if p.exists():
            return str(p)
    raise FileNotFoundError(f"executable {name} not found: source scripts/env.sh first")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--policies", type=int, default=5)
    args = ap.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    procs = []
    try:
        for name, params in (("observer", []), ("learner", ["-p", f"num_policies:={args.policies}"])):
            log = open(out / f"{name}.log", "w")
            procs.append(subprocess.Popen([_exe(name), "--ros-args", *params], stdout=log, stderr=log))
            print(f"started {name} (pid {procs[-1].pid}), log {out / (name + '.log')}")
        if procs[1].wait(timeout=120) != 0:
            print("learner failed, see its log", file=sys.stderr)
            return 1
        rclpy.init()
        node = rclpy.create_node("demo")
        status = query_status(node)
        node.destroy_node()
        rclpy.shutdown()
        print(format_status(status))
        print(f"total time {time.monotonic() - t0:.1f} s")
        return 0 if len(status.complete_policies) == args.policies else 1
    except KeyboardInterrupt:
        return 130
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


if __name__ == "__main__":
    raise SystemExit(main())
