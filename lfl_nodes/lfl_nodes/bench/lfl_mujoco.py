"""Table 3 (paper sec. 6.2) on MuJoCo, every arm (bench/experiment.py) -> docs/results/table3.*.

The experiment is the params file's, the one the three nodes run with
(``--params-file lfl_nodes/config/mujoco_halfcheetah.yaml``): the learner's PPO and observed
window, Algorithm 1's and T-REX's settings, the observer's PPO. ``--set observer.neural_state_head=128``
changes one parameter as if it were written in the file. Each seed's result is saved as it
finishes (``<results-dir>/table3_seeds/<env>/seed_<n>.json``), its metrics as CSV beside it
(``metrics/seed_<n>/``: a row per PPO update of the learner and of each arm, a row per reward fit;
bench/experiment.py's run_experiment); a rerun with the same experiment resumes. At the end
table3.{md,json,png} is rebuilt from every env's saved seeds.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from lfl_nodes.bench.experiment import (
    PPO_ARMS,
    ExperimentConfig,
    LearnerRun,
    experiment_from_params,
    run_experiment,
)
from lfl_nodes.bench.params import parse_sets
from lfl_nodes.bench.results import config_diff, repo_root, stamp
from lfl_nodes.bench.table3 import write_table3
from lfl_nodes.core.provenance import shown_path


def same_config(saved: dict | None, config: dict, cfg) -> bool:
    """``saved`` is ``config`` (results.config_diff: a field added to the code since it was saved counts
    as saved at its default)."""
    return saved is not None and not config_diff(saved, config, cfg)


def supersede(path: Path, metrics: Path, commit: str) -> Path:
    """Move a saved seed of an earlier experiment (and its metrics) to superseded/ beside it, as
    seed_<n>_<commit>[_<k>].json (never over another): an ablation row measured against that
    experiment still needs it as its reference."""
    base = path.parent / "superseded" / f"{path.stem}_{commit}"
    keep, k = base.with_suffix(".json"), 1
    while keep.exists():
        keep, k = base.parent / f"{base.name}_{k}.json", k + 1
    keep.parent.mkdir(exist_ok=True)
    path.replace(keep)
    if metrics.is_dir():
        (keep.parent / "metrics").mkdir(exist_ok=True)
        metrics.replace(keep.parent / "metrics" / keep.stem)
    return keep


def run_seeds(cfgs: list[ExperimentConfig], seed_dir: Path, meta: dict | None = None,
              learner_for: Callable[[ExperimentConfig], LearnerRun] | None = None) -> list[dict]:  # fmt: skip
    """Run (or load, when saved for the same config) one experiment per seed, saving each as it ends
    with ``meta`` (params file, overrides) and the date, machine and commit it ran at, and its
    metrics in seed_dir/metrics/seed_<n>/ (rewritten when the seed runs again). A seed saved for
    another experiment moves to seed_dir/superseded/seed_<n>_<its commit>.json.
    ``learner_for(cfg)``: a finished learner run for cfg (shared between experiments), else each runs its own."""
    seed_dir.mkdir(parents=True, exist_ok=True)
    results, t_run, ran = [], time.perf_counter(), 0
    for i, cfg in enumerate(cfgs):
        seed = cfg.learner.seed
        path = seed_dir / f"seed_{seed}.json"
        config = json.loads(json.dumps(asdict(cfg)))
        if path.exists():
            saved = json.loads(path.read_text())
            if same_config(saved.get("config"), config, cfg):
                logging.info(f"[seed {seed}] loaded from {path} (same experiment)")
                results.append(saved["result"])
                continue
            keep = supersede(path, seed_dir / "metrics" / f"seed_{seed}", saved.get("commit", "unknown"))
            logging.info(f"[seed {seed}] {path} is from another experiment (kept as {keep}): rerunning")
        t0 = time.perf_counter()
        learner = learner_for(cfg) if learner_for is not None else None
        metrics_dir = seed_dir / "metrics" / f"seed_{seed}"
        shutil.rmtree(metrics_dir, ignore_errors=True)  # another experiment's, or a run cut short
        r = run_experiment(cfg, progress=lambda m, s=seed: logging.info(f"[seed {s}] {m}"), learner=learner,
                           metrics_dir=metrics_dir)  # fmt: skip
        r["wall_seconds"] = time.perf_counter() - t0
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"config": config, "result": r, **(meta or {}), **stamp()}))
        tmp.replace(path)
        results.append(r)
        ran += 1
        left = len(cfgs) - i - 1
        eta = (time.perf_counter() - t_run) / ran * left
        done = ", ".join(f"{a} {v['sampled']:.2f} / {v['mean_action']:.2f}" for a, v in r["normalized"].items())
        logging.info(f"[seed {seed}] normalised (sampled / mean action): {done} "
                     f"({i + 1}/{len(cfgs)} seeds, ETA {eta / 60:.0f} min)")  # fmt: skip
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params-file", required=True,
                    help="the nodes' params file, e.g. lfl_nodes/config/mujoco_hopper.yaml")  # fmt: skip
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (shifting every seed of the file)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one parameter of the file (repeatable)")  # fmt: skip
    ap.add_argument("--arms", default=",".join(PPO_ARMS),
                    help=f"comma-separated PPO arms (default all: {','.join(PPO_ARMS)}; bc and learner_last "
                         "are always scored)")  # fmt: skip
    ap.add_argument("--oracle", action="store_true",
                    help="also Algorithm 1 + an observer on the learner's real policies (a reference)")  # fmt: skip
    ap.add_argument(
        "--results-dir", default="", help="where table3.{md,json,png} and the seeds go (default docs/results)"
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    arms = tuple(a.strip() for a in args.arms.split(",") if a.strip())
    try:
        overrides = parse_sets(args.set)
        cfgs = [experiment_from_params(args.params_file, s, overrides, args.oracle, arms) for s in range(args.seeds)]
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    env = cfgs[0].learner.env_id
    out_dir = Path(args.results_dir) if args.results_dir else repo_root() / "docs" / "results"
    # The file as the repo names it (results are read again from other directories and machines).
    meta = {"params_file": shown_path(args.params_file), "overrides": overrides}
    run_seeds(cfgs, out_dir / "table3_seeds" / env, meta)
    readme = None if args.results_dir else repo_root() / "README.md"
    md = write_table3(out_dir, readme)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
