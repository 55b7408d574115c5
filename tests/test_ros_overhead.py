"""The ROS-overhead bench's summary: the per-round ratio's median, not the ratio of the means."""

import json

from lfl_nodes.bench import ros_overhead


def _round(core: float, ros: float) -> dict:
    shares = {"node_cpu_share": 0.1, "subscriber_cpu_share": 0.05}
    return {"core": {"rate": core, "update_seconds": [1.0]}, "ros": {"rate": ros, "update_seconds": [1.1], **shares}}


def test_the_report_keeps_the_median_of_the_paired_rounds(tmp_path):
    args = ros_overhead.parser().parse_args(["--rounds", "3", "--results-dir", str(tmp_path)])
    cfg = ros_overhead.learner_config(args)
    # One slow round drags the means' ratio down; the median of the pairs ignores it.
    rounds = [_round(100.0, 99.0), _round(100.0, 98.0), _round(1000.0, 500.0)]
    md = ros_overhead._report(args, cfg, rounds, [(0, 1), (1, 0), (0, 1)])
    data = json.loads(md.with_suffix(".json").read_text())
    assert data["ratio"] == 0.98
    assert data["ratio_rounds"] == [0.99, 0.98, 0.5]
    assert abs(data["ratio_of_means"] - 697 / 1200) < 1e-12
    assert data["pinned_cores"] == [[0, 1], [1, 0], [0, 1]] and data["rounds"] == 3
    text = md.read_text()
    assert "**0.980**" in text and "pinned to its own core" in text
