"""Table 3 ablations (issue 16 item 6) -> docs/results/table3_ablations.{md,json}, one section per env.

An ablation file (lfl_nodes/config/ablations/<env>.yaml) names a params file, a number of seeds
and variants; each variant is that params file with a few parameters changed (``set``, as
``bench_lfl_mujoco --set``) and the PPO arms it needs. The baseline is Table 3's own saved seeds
of the same params file (docs/results/table3_seeds/<env>/). Variants whose learner is the
baseline's share one learner run per seed (an arm's result does not depend on the other arms
run beside it: each fit and PPO run seeds itself). A variant that leaves the clone as it was
(its ``bc`` scores equal the baseline's to the last digit) is compared with the baseline's
``clone_reward``: the same data, clone, PPO and budget.

Each (variant, seed) is saved as it ends under <results>/table3_ablations/<env>/<variant>/ and a
rerun resumes; the table is rebuilt from everything saved.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np
import yaml

from lfl_nodes.bench.experiment import (
    MODES,
    PPO_ARMS,
    LearnerRun,
    experiment_from_params,
    heldout_policies,
    learner_key,
    run_learner,
)
from lfl_nodes.bench.lfl_mujoco import run_seeds
from lfl_nodes.bench.results import config_diff, markdown_table, repo_root, write_results
from lfl_nodes.bench.table3 import fmt_iqm, load_seeds, not_as_now, prob_improvement, summary
from lfl_nodes.core.provenance import shown_path


def load_ablations(path: str | Path) -> dict:
    """The ablation file, checked: {"params_file", "seeds", "variants": {name: {"set", "arms", "why",
    "verdict"}}}. ``verdict`` (optional): what was decided from the measured rows, e.g. "kept" or "lost".
    A variant with an empty set is a control (``control: true``): the baseline rerun beside it. A
    variant's ``base`` (optional, as ``set``) is what it was measured against where that is not the
    params file as it is now (a setting changed in the file since): it runs base + set and is
    compared with runs of base alone."""
    path = Path(path)
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise SystemExit(f"error: {path}: {e}") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("variants"), dict) or "params_file" not in spec:
        raise SystemExit(f"error: {path}: needs params_file and a variants mapping")
    for name, v in spec["variants"].items():
        if not isinstance(v, dict) or not isinstance(v.get("set", {}), dict) or not isinstance(v.get("base", {}), dict):
            raise SystemExit(f"error: {path}: variant {name!r} needs a set mapping (and base, if any, a mapping)")
        if not v.get("set") and v.get("control") is not True:
            raise SystemExit(f"error: {path}: variant {name!r} changes nothing (a control says control: true)")
        if not isinstance(v.get("verdict", ""), str):
            raise SystemExit(f"error: {path}: variant {name!r}: verdict must be text")
        bad = set(v.get("arms", ["lfl"])) - set(PPO_ARMS)
        if bad or not str(name).isidentifier():
            raise SystemExit(f"error: {path}: variant {name!r}: unknown arms {sorted(bad)} or not a plain name")
    spec.setdefault("seeds", 3)
    return spec


def overrides(v: dict) -> dict:
    """What a variant runs: the params file with its base, then its set, applied."""
    return {**v.get("base", {}), **v.get("set", {})}


def variant_configs(spec: dict, name: str, seeds: int, base_only: bool = False) -> list:
    """The variant's experiment per seed (``base_only``: the one it is compared with)."""
    v = spec["variants"][name]
    arms = tuple(v.get("arms", ["lfl"]))
    sets_ = v.get("base", {}) if base_only else overrides(v)
    try:
        return [experiment_from_params(repo_root() / spec["params_file"], s, sets_, arms=arms)
                for s in range(seeds)]  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"error: variant {name}: {e}") from None


def run_ablations(spec: dict, out_dir: Path, seeds: int, only: list[str] | None = None) -> None:
    """Every variant on every seed (variant by variant, so that each row completes in turn)."""
    learners: dict[str, LearnerRun] = {}
    names = [n for n in spec["variants"] if not only or n in only]
    all_cfgs = {n: variant_configs(spec, n, seeds) for n in names}

    def learner_for(cfg):
        key = learner_key(cfg)
        if key not in learners:
            keep = {
                k
                for cs in all_cfgs.values()
                for c in cs
                if learner_key(c) == key
                for k in (*c.observed, *heldout_policies(c))
            }
            learners[key] = run_learner(cfg, lambda m: logging.info(f"[learner {cfg.learner.seed}] {m}"), keep)
        return learners[key]

    for name in names:
        cfgs = all_cfgs[name]
        logging.info(f"variant {name}: {spec['variants'][name].get('set', {})} on {seeds} seeds")
        env = cfgs[0].learner.env_id
        run_seeds(cfgs, out_dir / "table3_ablations" / env / name,
                  {"params_file": spec["params_file"], "overrides": overrides(spec["variants"][name]),
                   "variant": name}, learner_for=learner_for)  # fmt: skip


def _norm(records: list[dict], arm: str, mode: str) -> list[float]:
    return [r["result"]["normalized"][arm][mode] for r in records]


def same_learner(a: dict, b: dict) -> bool:
    """Whether two records observed the same learner run: its first and last observed policies score
    the same to the last digit in both modes. A seed's learner is the same run only on the same CPU
    model (float rounding differs between them and the runs diverge), and only at a commit that
    trains it the same way; equal scores say both, where a machine string would say neither."""
    return all(a["result"]["scores"][p] == b["result"]["scores"][p] for p in ("learner_first", "learner_last"))


def ran(record: dict, cfg) -> list[str]:
    """Where a saved record's experiment is not ``cfg`` (an ExperimentConfig); the PPO arms and the
    oracle run beside it do not count (each fit and PPO run seeds itself)."""
    diff = config_diff(record.get("config", {}), json.loads(json.dumps(asdict(cfg))), cfg)
    return [f for f in diff if f not in ("arms", "oracle")]


def same_learner_references(records: list[dict], pool: list[dict], base_cfgs: dict[int, object]) -> list:
    """Per record, a run of its seed's base experiment (``base_cfgs[seed]``: the params file, with the
    variant's base where it has one) on the same learner run (same_learner), from ``pool`` (Table 3's
    seeds, current and superseded, then every variant's); None where there is none."""
    out = []
    for r in records:
        seed = r["result"]["seed"]
        cfg = base_cfgs.get(seed)
        found = [b for b in pool if b is not r and b["result"]["seed"] == seed and cfg is not None and not ran(b, cfg)]
        found = [b for b in found if same_learner(r, b)]
        # Equal configs on one learner run give equal results; still, prefer the run of the record's
        # own commit, then the newest.
        found.sort(key=lambda b: (b.get("commit") == r.get("commit"), b.get("date", "")), reverse=True)
        out.append(found[0] if found else None)
    return out


def cpu(record: dict) -> str:
    """The CPU model of a record's machine string ("vm (2 cores, <model>, Python ...)")."""
    m = re.search(r"cores, (.*?), Python", record.get("machine", ""))
    return m.group(1) if m else record.get("machine", "unknown")


def variant_row(name: str, v: dict, records: list[dict], refs: list) -> dict:
    """One row: the variant's lfl (and clone_reward: its own, else the reference's where the clone is
    the same) against the lfl of the same seeds' references (same_learner_references)."""
    seeds = [r["result"]["seed"] for r in records]
    base_recs = [b for b in refs if b is not None]
    row = {"variant": name, "set": v.get("set", {}), "base": v.get("base", {}), "why": v.get("why", ""),
           "verdict": v.get("verdict", ""), "seeds": seeds,
           "commits": sorted({r.get("commit", "unknown") for r in records}),
           "cpus": sorted({cpu(r) for r in records})}  # fmt: skip
    for mode in MODES:
        lfl = _norm(records, "lfl", mode)
        row[f"lfl_{mode}"] = summary(lfl)
        if "clone_reward" in records[0]["result"]["normalized"]:
            clone, src = _norm(records, "clone_reward", mode), "own"
        elif len(base_recs) == len(records) and all(
            r["result"]["scores"]["bc"] == b["result"]["scores"]["bc"] for r, b in zip(records, base_recs, strict=True)
        ):
            clone, src = _norm(base_recs, "clone_reward", mode), "baseline (same clone)"
        else:
            clone, src = None, "none"
        row["clone_reward_source"] = src
        if clone is not None:
            row[f"clone_reward_{mode}"] = summary(clone)
            row[f"p_lfl_gt_clone_{mode}"] = prob_improvement(lfl, clone)
        row[f"bc_{mode}"] = summary(_norm(records, "bc", mode))
        if len(base_recs) == len(records):
            row[f"delta_vs_baseline_{mode}"] = summary(np.subtract(lfl, _norm(base_recs, "lfl", mode)).tolist())
    corr = [r["result"]["reward_corr"]["lfl"] for r in records]
    row["reward_corr_learner"] = float(np.mean([c["learner"] for c in corr]))
    row["reward_corr_all_per_step"] = float(np.mean([c["all_per_step"] for c in corr]))
    row["lfl_final_ln_std"] = float(np.mean([r["result"]["curves"]["lfl"][-1]["ln_std"] for r in records]))
    clone = row.get("clone_reward_mean_action")
    row["lfl_beats_clone_both_modes"] = bool(clone) and all(
        row[f"lfl_{m}"]["iqm"] > row[f"clone_reward_{m}"]["iqm"] for m in MODES
    )
    return row


def sets(overrides: dict) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in overrides.items())


def fmt_delta(d: dict) -> str:
    lo, hi = d["ci"]
    return f"{d['iqm']:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def fmt(s: dict | None) -> str:
    return "-" if not s else fmt_iqm(s)


def ablation_env(spec: dict) -> str:
    """The env every variant of the file runs (refused where a variant's ``set`` changes it)."""
    envs = {name: variant_configs(spec, name, 1)[0].learner.env_id for name in spec["variants"]}
    if len(set(envs.values())) != 1:
        raise SystemExit(f"error: {spec['_path']}: the variants run different envs {envs}")
    return next(iter(envs.values()))


def env_section(spec: dict, out_dir: Path) -> tuple[str, dict, str]:
    """One ablation file's env: (env, its JSON, its markdown section): the baseline row (Table 3's
    seeds) and one row per saved variant."""
    env = ablation_env(spec)
    rows, not_run = _rows(spec, out_dir, env)
    return env, {"ablation_file": spec["_path"], "rows": rows, "not_run": not_run}, _section(spec, env, rows, not_run)


def _rows(spec: dict, out_dir: Path, env: str) -> tuple[list[dict], list[dict]]:
    """The baseline's row (Table 3's seeds) and a row per variant with saved seeds; the variants not run."""
    t3 = out_dir / "table3_seeds" / env
    base_all = {r["result"]["seed"]: r for r in load_seeds(t3)}
    seeds = range(int(spec["seeds"]))
    stale = {s: not_as_now(r) for s, r in base_all.items()}
    base_recs = [base_all[s] for s in seeds if s in base_all]
    # Where Table 3 is being rerun, its seeds of the params file as it is now, not a mix of both.
    base_recs = [r for r in base_recs if not stale[r["result"]["seed"]]] or base_recs
    rows = []
    if base_recs:
        rows.append(variant_row("baseline", {"why": f"{spec['params_file']} (Table 3's seeds)"},
                                base_recs, base_recs))  # fmt: skip
        rows[0]["stale"] = sorted({f for r in base_recs for f in stale[r["result"]["seed"]]})
    variants = out_dir / "table3_ablations" / env
    saved = {name: load_seeds(variants / name) for name in spec["variants"]}
    # References: every saved run of this env, current or superseded (a rerun keeps the old one).
    pool = [*base_all.values(), *load_seeds(t3 / "superseded"), *(r for recs in saved.values() for r in recs),
            *(r for name in spec["variants"] for r in load_seeds(variants / name / "superseded"))]  # fmt: skip
    not_run = []
    for name, v in spec["variants"].items():
        recs = saved[name]
        if not recs:
            not_run.append({"variant": name, "set": v.get("set", {}), "why": v.get("why", "")})
            continue
        n = max(r["result"]["seed"] for r in recs) + 1
        now, base = variant_configs(spec, name, n), variant_configs(spec, name, n, base_only=True)
        stale = {r["result"]["seed"]: ran(r, now[r["result"]["seed"]]) for r in recs}
        # A stale seed (not the variant as the files give it now) is compared with nothing: what
        # its base was is not known.
        base = {s: c for s, c in enumerate(base) if not stale.get(s)}
        row = variant_row(name, v, recs, same_learner_references(recs, pool, base))
        row["stale"] = sorted({f for d in stale.values() for f in d})
        rows.append(row)
    return rows, not_run


def _section(spec: dict, env: str, rows: list[dict], not_run: list[dict]) -> str:
    """The env's markdown: its table, each row's why and verdict, and what is stale or not run."""
    header = ["variant", "set", "seeds", "lfl sampled", "lfl mean action", "clone_reward sampled",
              "clone_reward mean action", "P(lfl > clone) mean action", "lfl - baseline lfl (mean action)",
              "bc mean action", "corr (learner)", "corr per step", "lfl ln std", "CPU"]  # fmt: skip
    table = []
    for r in rows:
        d = r.get("delta_vs_baseline_mean_action")
        table.append([
            r["variant"] + (" (stale)" if r.get("stale") else ""),
            (sets(r["set"]) or ("-" if r["variant"] == "baseline" else "control"))
            + (f" on {sets(r['base'])}" if r.get("base") else ""),
            len(r["seeds"]),
            fmt(r["lfl_sampled"]), fmt(r["lfl_mean_action"]), fmt(r.get("clone_reward_sampled")),
            fmt(r.get("clone_reward_mean_action")) + ("" if r["clone_reward_source"] == "own" else " (b)"),
            f"{r['p_lfl_gt_clone_mean_action']:.2f}" if "p_lfl_gt_clone_mean_action" in r else "-",
            "-" if d is None or r["variant"] == "baseline" or r["set"] == {} else fmt_delta(d),
            fmt(r["bc_mean_action"]), f"{r['reward_corr_learner']:.2f}", f"{r['reward_corr_all_per_step']:.2f}",
            f"{r['lfl_final_ln_std']:.2f}", ", ".join(r["cpus"]),
        ])  # fmt: skip
    why = "\n".join(
        f"- `{r['variant']}`" + (f" (**{r['verdict']}**)" if r.get("verdict") else "") + f": {r['why']}"
        for r in rows
        if r["why"]
    )
    stale_rows = [
        f"`{r['variant']}` ({', '.join(r['stale'])})" for r in rows if r.get("stale") and r["variant"] != "baseline"
    ]
    if rows and rows[0]["variant"] == "baseline" and rows[0]["stale"]:
        why += (f"\n\nThe baseline is stale: Table 3's seeds are not `{spec['params_file']}` as it is now "
                f"({', '.join(rows[0]['stale'])}; `scripts/bench_lfl_mujoco --params-file {spec['params_file']}` "
                "reruns them).")  # fmt: skip
    if stale_rows:
        why += ("\n\nStale (saved seeds that are not the variant as the files give it now, differing in the "
                "fields named; rerunning this ablation file reruns them): " + ", ".join(stale_rows) + ".")  # fmt: skip
    if not_run:
        why += (
            f"\n\nNot run yet on {env}: "
            + ", ".join(f"`{r['variant']}` ({sets(r['set']) or 'control'})" for r in not_run)
            + "."
        )
    return f"## {env}\n\n`scripts/bench_ablations {spec['_path']}`\n\n" + markdown_table(header, table) + "\n\n" + why


def one_file_per_env(specs: list[dict]) -> None:
    envs = [ablation_env(spec) for spec in specs]
    if len(set(envs)) != len(envs):
        raise SystemExit(f"error: two ablation files for one env: {sorted(envs)} ({[s['_path'] for s in specs]})")


def table_specs(path: str) -> tuple[dict, list[dict]]:
    """The ablation file to run and every file of the table: the repo's (lfl_nodes/config/ablations/),
    where ``path`` takes the place of its own env's file; checked before anything runs."""
    spec = load_ablations(path)
    spec["_path"] = shown_path(path)
    env = ablation_env(spec)
    specs = [spec]
    for other in sorted((repo_root() / "lfl_nodes" / "config" / "ablations").glob("*.yaml")):
        o = load_ablations(other) | {"_path": shown_path(other)}
        if other.resolve() != Path(path).resolve() and ablation_env(o) != env:
            specs.append(o)
    specs.sort(key=lambda s: Path(s["_path"]).name)
    one_file_per_env(specs)
    return spec, specs


def write_ablations(specs: list[dict], out_dir: Path) -> Path:
    """table3_ablations.{md,json}: one section per ablation file (one env each)."""
    one_file_per_env(specs)
    sections = [env_section(spec, out_dir) for spec in specs]
    md = ("# Table 3 ablations (issue 16 item 6)\n\n"
          "Normalised scores (0 = the learner's first observed "
          "policy, 1 = its last, each mode against the learner in the same mode), IQM over the seeds "
          "[95 % bootstrap CI]. (b): the baseline's clone_reward, where the variant's clone is the "
          "baseline's to the last digit. lfl - baseline lfl: IQM over seeds of the paired difference "
          "[95 % bootstrap CI] against the baseline's run on the same learner run (its learner scores "
          "the same to the last digit: Table 3's seed or a control's; a seed's learner is the same run "
          "only on the same CPU model); - where there is none. corr: Pearson correlation of "
          "lfl's segment returns with the true ones on the learner's policies, and over every source "
          "per step (the learner's policies and the final policies of the arms the row ran: it compares "
          "only between rows that ran the same arms).\n\n"
          + "\n\n".join(m for _, _, m in sections) + "\n")  # fmt: skip
    data = {"envs": {env: d for env, d, _ in sections}}
    return write_results("table3_ablations", data, md, out_dir)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ablations", help="e.g. lfl_nodes/config/ablations/halfcheetah.yaml")
    ap.add_argument("--seeds", type=int, default=0, help="seeds 0..N-1 (default: the file's)")
    ap.add_argument("--only", default="", help="comma-separated variants to run (default all)")
    ap.add_argument("--table-only", action="store_true", help="rebuild the table from what is saved")
    ap.add_argument("--results-dir", default="", help="where the table and the saved seeds go (default docs/results)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    spec, specs = table_specs(args.ablations)
    out_dir = Path(args.results_dir) if args.results_dir else repo_root() / "docs" / "results"
    if not args.table_only:
        only = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = set(only) - set(spec["variants"])
        if unknown:
            raise SystemExit(f"error: unknown variants {sorted(unknown)}")
        run_ablations(spec, out_dir, args.seeds or int(spec["seeds"]), only)
    print(write_ablations(specs, out_dir).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
