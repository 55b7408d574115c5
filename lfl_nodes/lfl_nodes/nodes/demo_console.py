"""The demo's console and plot: progress echoed from the nodes' logs, the curves of Figure 4."""

from __future__ import annotations

import re
import time
from pathlib import Path

# Log lines worth echoing, by node: every learner update, each reward fit's phase and model, every
# observer update. The rest stays in the node's log file.
ECHO = {
    "learner": re.compile(r"\bupdate \d+/\d+ \(policy"),
    "observer": re.compile(r"(Algorithm 1|T-REX) on|reward model v\d+ on|failed"),
    "observer_policy": re.compile(r"training PPO|observer update|switched to|failed"),
}
_PREFIX = re.compile(r"^\[(INFO|WARN|ERROR)\] \[[\d.]+\] \[[^\]]+\]: ")


class LogEcho:
    """Prints the progress lines the nodes append to their log files, as they appear, each after
    the seconds since the echo started (when it was seen: within a poll of when it was written)."""

    def __init__(self, logs: dict[str, Path]):
        self.logs, self.offsets = logs, dict.fromkeys(logs, 0)
        self.t0 = time.monotonic()

    def poll(self) -> None:
        for name, path in self.logs.items():
            if name not in ECHO or not path.exists():
                continue
            with open(path, errors="replace") as f:
                f.seek(self.offsets[name])
                chunk = f.read()
            end = chunk.rfind("\n") + 1  # a line still being written waits for the next poll
            self.offsets[name] += len(chunk[:end].encode())
            for line in chunk[:end].splitlines():
                if ECHO[name].search(line):
                    print(f"{time.monotonic() - self.t0:7.1f} s [{name}] {_PREFIX.sub('', line)}", flush=True)


def shutdown_verdict(returncode: int, log: str) -> str:
    """How a node ended after SIGINT: "ok"; "teardown_hung" when its watchdog (spin_node) ended it
    after it had closed, i.e. with everything it owns persisted and only DDS teardown left: no
    loss, a warning; "failed" otherwise."""
    if returncode in (0, -2):  # 0, or killed by the SIGINT itself
        return "ok"
    before, timed_out, _ = log.partition("Timeout (")
    if returncode == 1 and timed_out and "closed; destroying the node" in before:
        return "teardown_hung"
    return "failed"


def plot_curves(w, path: Path, title: str, grid: bool = True) -> None:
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
