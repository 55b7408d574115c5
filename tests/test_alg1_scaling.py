"""bench/alg1_scaling: Algorithm 1's fit time and peak memory over policies x pairs per policy."""

from __future__ import annotations

import json
from pathlib import Path

from lfl_nodes.bench.alg1_scaling import PHASES, main

CONFIG = Path(__file__).resolve().parents[1] / "lfl_nodes" / "config"


def test_every_cell_is_fitted_on_its_own_policies_and_envs_in_its_own_process(tmp_path):
    # demo_tiny: 2 envs x 256 steps a policy, 30-step fits; 3 policies recorded, every env of each.
    main(["--params-file", str(CONFIG / "demo_tiny.yaml"), "--policies", "2,3", "--envs", "1,2",
          "--results-dir", str(tmp_path)])  # fmt: skip
    data = json.loads((tmp_path / "alg1_scaling.json").read_text())
    rows = data["rows"]
    assert [(r["policies"], r["pairs_per_policy"]) for r in rows] == [(2, 256), (2, 512), (3, 256), (3, 512)]
    assert all(r["device"] == "cpu" and r["seconds"] > 0 and r["peak_rss_mb"] > 100 for r in rows)
    # The phases are the fit's own timings: they add up to at most its wall time.
    assert all(set(PHASES) <= set(r["phases"]) and sum(r["phases"][k] for k in PHASES) <= r["seconds"] for r in rows)
    md = (tmp_path / "alg1_scaling.md").read_text()
    assert "| 3 | 512 |" in md and "Paper size" not in md and data["commit"]
