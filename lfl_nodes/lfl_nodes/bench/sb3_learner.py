"""The observer on a learner this project did not write: Stable-Baselines3's PPO (SB3's defaults)
observed live over DDS -> docs/results/sb3_learner.{md,json,png}.

Each run is ``scripts/demo --params-file <file> --seed <n>`` with a params file whose learner is
``backend: sb3`` (lfl_nodes/config/sb3_<env>.yaml): the learner node runs SB3 and publishes
its rollouts through LfLCallback, and the project's observer and observer_policy nodes, in
their own processes, fit the reward and train on it. Every score is the true return on fixed
evaluation seeds, sampled and on the mean action, each normalised against the learner's first
and last observed policies in the same mode. After each live run, the controls of Table 3 train
offline from the observer's checkpoint (observer_train, the observer_policy section's PPO, seed
and evaluation): ``clone_reward`` (alpha_m ln pi_phi of the checkpoint's clone, no consistency
step) and ``zero_reward`` (r = 0). Each run's result is saved as it finishes
(``<results-dir>/sb3_learner/<env>/seed_<n>.json``), its metrics as CSV beside it (``metrics/seed_<n>/``:
the live run's learner, algorithm1 and observer_policy files, a file per control with a row per PPO
update); a rerun with the same experiment resumes.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lfl_nodes.bench.results import markdown_table, repo_root, stamp, write_results
from lfl_nodes.bench.table3 import iqm
from lfl_nodes.core.buffer import TrajectoryBuffer
from lfl_nodes.core.checkpoint import atomic_write, decode_tensors, latest_checkpoint, load_checkpoint
from lfl_nodes.core.controls import clone_reward_model, zero_reward
from lfl_nodes.core.evaluation import normalized_score
from lfl_nodes.core.observer import reward_function
from lfl_nodes.core.reward_model import RewardModelResult
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.trajectory_store import load_chunk, stored_chunks, stored_runs
from lfl_nodes.nodes import observer_train

DEFAULT_PARAMS = ("lfl_nodes/config/sb3_halfcheetah.yaml", "lfl_nodes/config/sb3_hopper.yaml")
CONTROLS = ("clone_reward", "zero_reward")
ROWS = ("learner_first", "learner_last", "observer", "bc")
KEYS = (*ROWS, "normalized", *(f"{k}_mean_action" for k in ROWS), "normalized_mean_action")


def expected_config(params_file: str, seed: int) -> dict:
    """The node sections the demo will run with (the file, the learner's seed and SB3), as its
    results.json records them."""
    from lfl_nodes.nodes.demo import experiment

    run = experiment(_path(params_file), {"learner": {"seed": seed}, "observer_policy": {"seed": seed + 1}})
    if run["learner"] != "sb3":
        raise ValueError(f"{params_file}: the learner section must say backend: sb3")
    return json.loads(json.dumps(run["sections"]))


def same_experiment(record: dict, config: dict) -> bool:
    """A saved run's config is ``config`` but for what the demo set for that run alone (its paths and
    waits, ``run_params``)."""
    local = record.get("run_params", {})
    strip = lambda c: {n: {k: v for k, v in s.items() if k not in local.get(n, {})} for n, s in c.items()}  # noqa: E731
    return strip(record.get("config", {})) == strip(config)


def _path(params_file: str) -> Path:
    """A params file as given, or relative to the checkout (the defaults)."""
    p = Path(params_file)
    return p if p.is_absolute() or p.exists() else repo_root() / p


def run_one(params_file: str, seed: int, out: Path, timeout_s: float) -> dict:
    """One live run of the three nodes (the demo), its results.json. The demo's console goes to
    <out>.console.log; its progress lines (every learner and observer update, each Algorithm 1
    phase, with rates and ETAs) are logged here too."""
    cmd = [sys.executable, "-m", "lfl_nodes.nodes.demo", "--params-file", str(_path(params_file)), "--seed", str(seed),
           "--out", str(out), "--timeout", str(timeout_s)]  # fmt: skip
    with open(out.parent / f"{out.name}.console.log", "w") as log:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, errors="replace")
        for line in p.stdout:
            log.write(line)
            if line.startswith("  ["):  # the demo's echo of a node's progress line
                logging.info(f"[{out.name}] {line.strip()}")
        returncode = p.wait()
    if returncode != 0:
        raise RuntimeError(f"demo exited {returncode}: see {out.parent / (out.name + '.console.log')} and {out}")
    return json.loads((out / "results.json").read_text())


def observed_trajectories(observer_dir: Path, policies: list[int]) -> list[Trajectory]:
    """The trajectories of ``policies`` as the observer stored them (each chunk verified on load)."""
    buf, chunks = TrajectoryBuffer(), observer_dir / "chunks"
    for run in stored_runs(chunks):
        for path in stored_chunks(chunks, run):
            buf.add(*load_chunk(path))
    return [t for t in buf.trajectories() if t.policy_index in set(policies)]


def control_arms(run_dir: Path, params_file: str, seed: int, result: dict) -> dict:
    """PPO from the live observer's last checkpoint's clone on each control, as observer_policy
    trained on the recovered reward: {arm: {"sampled", "mean_action", "normalized",
    "normalized_mean_action"}}."""
    ckpt = latest_checkpoint(run_dir / "observer" / "checkpoints")  # by version number, not name
    if ckpt is None:
        raise FileNotFoundError(f"{run_dir / 'observer' / 'checkpoints'}: no reward model checkpoint")
    header, _, policy_bytes = load_checkpoint(ckpt)
    a = header.architecture
    clone = {k: torch.as_tensor(v) for k, v in decode_tensors(policy_bytes, header.policy_sha256, str(ckpt)).items()}
    model = RewardModelResult({}, a, clone, np.asarray(header.obs_mean), np.asarray(header.obs_var), header.obs_count,
                              list(header.policy_indices), {})  # fmt: skip
    q = a.get("algorithm1", {}).get("absorbing_quantile", -1.0)
    trajectories = observed_trajectories(run_dir / "observer", header.policy_indices) if q >= 0 else []
    rewards = {"clone_reward": reward_function(clone_reward_model(model, trajectories, a["alpha_m"], q)),
               "zero_reward": zero_reward}  # fmt: skip
    node_cfg, ppo = observer_train.configs(str(_path(params_file)), {"seed": seed + 1})
    out = {}
    for arm in CONTROLS:
        arm_dir = run_dir / arm
        if arm_dir.exists():  # cut short before: train again
            shutil.rmtree(arm_dir)
        curve = observer_train.train_policy(ckpt, arm_dir, node_cfg, ppo, progress=lambda m, arm=arm:
                                            logging.info(f"  {arm}: {m}"), reward_fn=rewards[arm])  # fmt: skip
        s, m = curve[-1]["return"], curve[-1]["mean_action_return"]
        out[arm] = {"sampled": s, "mean_action": m,
                    "normalized": normalized_score(s, result["learner_first"], result["learner_last"]),
                    "normalized_mean_action": normalized_score(m, result["learner_first_mean_action"],
                                                               result["learner_last_mean_action"])}  # fmt: skip
    return out


def keep_metrics(run_dir: Path, dest: Path) -> None:
    """A run's metrics beside its saved result: the demo's metrics/*.csv and each control's
    PPO updates (observer_train's metrics.csv) as <control>.csv."""
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    files = {f.name: f for f in sorted((run_dir / "metrics").glob("*.csv"))}
    controls = {f"{arm}.csv": run_dir / arm / "metrics.csv" for arm in CONTROLS}
    files |= {name: f for name, f in controls.items() if f.exists()}
    for name, f in files.items():
        shutil.copy(f, dest / name)


def _save(path: Path, record: dict) -> None:
    atomic_write(path, json.dumps(record, indent=2).encode())


def run_all(params_files: list[str], seeds: int, seed_dir: Path, work: Path, timeout_s: float) -> list[dict]:
    """Run (or load, when saved for the same experiment) every (params file, seed)."""
    jobs = [(f, s, expected_config(f, s)) for f in params_files for s in range(seeds)]
    records, t_run, ran = [], time.perf_counter(), 0
    for i, (f, s, config) in enumerate(jobs):
        env = config["learner"]["env_id"]
        path = seed_dir / env / f"seed_{s}.json"
        out = work / env / f"seed_{s}"
        record = json.loads(path.read_text()) if path.exists() else None
        if (
            record is not None
            and same_experiment(record, config)
            and (record.get("arms") or (out / "observer" / "checkpoints").is_dir())
        ):
            logging.info(f"[{env} seed {s}] loaded from {path} (same experiment)")
        else:  # not run, another experiment, or the controls still to train and the run's checkpoint gone
            if out.exists():  # a run cut short: the demo never resumes an observer directory
                shutil.rmtree(out)
            out.parent.mkdir(parents=True, exist_ok=True)
            logging.info(f"[{env} seed {s}] running the three nodes with an SB3 learner (logs in {out})")
            res = run_one(f, s, out, timeout_s)
            record = {"config": res["config"], "run_params": res.get("run_params", {}), "params_file": f,
                      "result": {k: res.get(k) for k in (*KEYS, "env", "seed", "wall_seconds", "observed_policies",
                                                         "bc_normalized", "bc_normalized_mean_action")},
                      **stamp()}  # fmt: skip
            _save(path, record)
        if not record.get("arms"):
            logging.info(f"[{env} seed {s}] the controls {', '.join(CONTROLS)} from {out / 'observer'}")
            record["arms"] = control_arms(out, f, s, record["result"])
            record["arms_stamp"] = stamp()
            keep_metrics(out, seed_dir / env / "metrics" / f"seed_{s}")
            _save(path, record)
        else:
            records.append(record)
            continue
        records.append(record)
        ran += 1
        eta = (time.perf_counter() - t_run) / ran * (len(jobs) - i - 1)
        r = record["result"]
        arms = "; ".join(f"{k} {v['normalized']:.2f} / {v['normalized_mean_action']:.2f}"
                         for k, v in record["arms"].items())  # fmt: skip
        logging.info(f"[{env} seed {s}] normalised observer {r['normalized']:.2f} sampled, "
                     f"{r['normalized_mean_action']:.2f} mean action; clone {r['bc_normalized']:.2f} / "
                     f"{r['bc_normalized_mean_action']:.2f}; {arms} ({i + 1}/{len(jobs)} runs, "
                     f"ETA {eta / 60:.0f} min)")  # fmt: skip
    return records


def _agg(values: list[float]) -> str:
    x = np.asarray(values, np.float64)
    return f"{x.mean():.2f} +- {x.std():.2f} (IQM {iqm(x):.2f})"


def write_tables(records: list[dict], out_dir: Path) -> Path:
    runs = [{"env": r["result"]["env"], "seed": r["result"]["seed"], **{k: r["result"][k] for k in KEYS},
             "bc_normalized": r["result"]["bc_normalized"],
             "bc_normalized_mean_action": r["result"]["bc_normalized_mean_action"],
             "wall_seconds": r["result"]["wall_seconds"], "run_commit": r["commit"], "arms": r["arms"],
             "arms_commit": r["arms_stamp"]["commit"]} for r in records]  # fmt: skip
    envs = sorted({r["env"] for r in runs})
    rows = [[r["env"], r["seed"], f"{r['learner_first']:.1f} -> {r['learner_last']:.1f}",
             f"{r['observer']:.1f} (**{r['normalized']:.2f}**)", f"{r['bc']:.1f} ({r['bc_normalized']:.2f})",
             f"{r['learner_first_mean_action']:.1f} -> {r['learner_last_mean_action']:.1f}",
             f"{r['observer_mean_action']:.1f} (**{r['normalized_mean_action']:.2f}**)",
             f"{r['bc_mean_action']:.1f} ({r['bc_normalized_mean_action']:.2f})",
             *(f"{r['arms'][a]['sampled']:.1f} ({r['arms'][a]['normalized']:.2f}) / "
               f"{r['arms'][a]['mean_action']:.1f} ({r['arms'][a]['normalized_mean_action']:.2f})" for a in CONTROLS),
             f"{r['wall_seconds']:.0f}", f"{r['run_commit']} / {r['arms_commit']}"] for r in runs]  # fmt: skip
    head = ["env", "seed", "learner first -> last, sampled", "observer, sampled", "clone, sampled",
            "learner first -> last, mean action", "observer, mean action", "clone, mean action",
            *(f"{a}, sampled / mean action" for a in CONTROLS), "seconds (live run)",
            "commit (live run / controls)"]  # fmt: skip
    agg = []
    for env in envs:
        rs = [r for r in runs if r["env"] == env]
        agg.append(
            f"- **{env}**, {len(rs)} seeds: observer {_agg([r['normalized'] for r in rs])} sampled, "
            f"{_agg([r['normalized_mean_action'] for r in rs])} on the mean action; the clone "
            f"{_agg([r['bc_normalized'] for r in rs])} / {_agg([r['bc_normalized_mean_action'] for r in rs])}; "
            + "; ".join(f"{a} {_agg([r['arms'][a]['normalized'] for r in rs])} / "
                        f"{_agg([r['arms'][a]['normalized_mean_action'] for r in rs])}" for a in CONTROLS)
        )  # fmt: skip
    files = sorted({r["params_file"] for r in records})
    body = f"""# The observer on a Stable-Baselines3 learner, live over DDS

`scripts/bench_sb3_learner` ({", ".join(f"`{f}`" for f in files)}): SB3's `PPO("MlpPolicy", env)`
with SB3's defaults (one env, 2048 steps per rollout) in the learner node, each observed rollout
published through `LfLCallback`; the project's observer and observer_policy nodes in their own
processes (the demo's pipeline). Normalised: 0 = the learner's first observed policy, 1 = its last,
each mode against the learner in the same mode. A narrower action std alone wins sampled returns;
the mean-action columns say whether the policy is better. The controls train offline from the
same checkpoint's clone with the observer policy's PPO, seed and evaluation: `clone_reward` on
alpha_m ln pi_phi (no consistency step), `zero_reward` on r = 0. Findings:
[analysis_sb3_learner.md](analysis_sb3_learner.md). ![sb3_learner](sb3_learner.png)

{markdown_table(head, rows)}

{chr(10).join(agg)}
"""
    md = write_results("sb3_learner", {"runs": runs, "params_files": files}, body, out_dir)
    _plot(runs, envs, out_dir / "sb3_learner.png")
    return md


def _plot(runs: list[dict], envs: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(envs), figsize=(7 * len(envs), 3.8), squeeze=False)
    names = ("observer", "clone", *CONTROLS)
    for ax, env in zip(axes[0], envs, strict=True):
        rs = [r for r in runs if r["env"] == env]
        values = {"observer": lambda r, sfx: r["normalized" + sfx], "clone": lambda r, sfx: r["bc_normalized" + sfx],
                  **{a: (lambda r, sfx, a=a: r["arms"][a]["normalized" + sfx]) for a in CONTROLS}}  # fmt: skip
        for j, name in enumerate(names):
            for m, suffix in enumerate(("", "_mean_action")):  # sampled, mean action
                ax.scatter(2 * j + m + np.linspace(-0.15, 0.15, len(rs)), [values[name](r, suffix) for r in rs],
                           color=f"C{j}", marker="o" if m == 0 else "s")  # fmt: skip
        ax.set_xticks(range(2 * len(names)), [f"{n}\n{m}" for n in names for m in ("sampled", "mean act.")],
                      fontsize=7)  # fmt: skip
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.axhline(0.0, color="gray", lw=0.8, ls=":")
        ax.set_title(f"{env}: SB3 learner")
        ax.set_ylabel("normalised (1 = learner's last)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params-file", action="append", default=[],
                    help=f"a params file with backend: sb3 (repeatable; default {', '.join(DEFAULT_PARAMS)})"
                    )  # fmt: skip
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (the learner's; the observer policy's + 1)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="give up on one run after this many seconds")
    ap.add_argument("--results-dir", default="", help="default docs/results")
    ap.add_argument("--work-dir", default="out/bench_sb3_learner", help="the runs' logs and checkpoints")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    files = args.params_file or list(DEFAULT_PARAMS)
    out_dir = Path(args.results_dir) if args.results_dir else repo_root() / "docs" / "results"
    try:
        records = run_all(files, args.seeds, out_dir / "sb3_learner", Path(args.work_dir), args.timeout)
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(write_tables(records, out_dir).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
