"""bench/learner_curve: the learner's run scored in both modes beside the zero action."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lfl_nodes.bench.learner_curve import main, verdict
from lfl_nodes.core.policy import zero_action_return

CONFIG = Path(__file__).resolve().parents[1] / "lfl_nodes" / "config"


def test_the_curve_scores_every_nth_and_each_observed_policy_beside_the_zero_action(tmp_path):
    # The file's window is policies 1..2 (num_updates 3); the run goes on to policy 3.
    tiny = ["--params-file", str(CONFIG / "demo_tiny.yaml"), "--results-dir", str(tmp_path)]
    with pytest.raises(SystemExit, match="anneal_updates"):  # the decay would stretch with the run
        main([*tiny, "--run-updates", "4"])
    main([*tiny, "--set", "learner.anneal_updates=4", "--run-updates", "4", "--every", "3"])
    data = json.loads((tmp_path / "learner_curve_InvertedPendulum-v5.json").read_text())
    rows = data["rows"]
    # every 3rd (0, 3), the observed ones (1, 2) and the last (3)
    assert [r["update"] for r in rows] == [0, 1, 2, 3] and [r["observed"] for r in rows] == [False, True, True, False]
    assert [r["env_steps"] for r in rows] == [512, 1024, 1536, 2048]
    assert data["zero_action"] == zero_action_return("InvertedPendulum-v5", 2, 10_000)
    assert data["verdict"]["mean_action"]["last"] == rows[2]["mean_action"]  # the window's last
    assert data["verdict"]["sampled"]["above_zero_action"] == (rows[2]["sampled"] > data["zero_action"])
    assert (tmp_path / "learner_curve_InvertedPendulum-v5.png").stat().st_size > 5_000
    assert data["commit"] and "zero action" in (tmp_path / "learner_curve_InvertedPendulum-v5.md").read_text().lower()
    main([*tiny, "--set", "learner.num_envs=1", "--tag", "one_env"])
    other = json.loads((tmp_path / "learner_curve_InvertedPendulum-v5_one_env.json").read_text())
    assert [r["env_steps"] for r in other["rows"]] == [256, 512, 768] and other["sets"] == ["learner.num_envs=1"]


def test_the_verdict_asks_for_a_last_policy_above_the_zero_action_and_above_the_first():
    rows = [{"update": k, "observed": k >= 1, "sampled": s, "mean_action": m}
            for k, s, m in ((0, 5.0, 5.0), (1, 10.0, 30.0), (2, 20.0, 25.0))]  # fmt: skip
    v = verdict(rows, zero=15.0)
    assert v["sampled"] == {"first": 10.0, "last": 20.0, "above_zero_action": True, "rising": True}
    assert v["mean_action"] == {"first": 30.0, "last": 25.0, "above_zero_action": True, "rising": False}
    assert verdict([{**r, "observed": False} for r in rows], 0.0) == {}


@pytest.mark.parametrize(
    "flags, problem",
    [(["--every", "0"], "--every must be >= 1"), (["--tag", "../x"], "--tag may hold"),
     (["--set", "learner.anneal_updates=4", "--run-updates", "2"], "needs at least the file's num_updates")],
)  # fmt: skip
def test_bad_flags_are_refused_before_anything_runs(tmp_path, flags, problem):
    with pytest.raises(SystemExit, match=problem):
        main(["--params-file", str(CONFIG / "demo_tiny.yaml"), "--results-dir", str(tmp_path), *flags])
    assert not list(tmp_path.iterdir())
