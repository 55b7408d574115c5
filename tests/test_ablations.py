"""Table 3 ablations: shared learner runs, the residual reward, and the ablation table's controls."""

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from lfl_nodes.bench import ablations
from lfl_nodes.bench.experiment import (
    ExperimentConfig,
    experiment_from_params,
    learner_key,
    run_experiment,
    run_learner,
)
from lfl_nodes.core.algorithm1 import Algorithm1Config, RewardFunction, fit_reward
from lfl_nodes.core.controls import clone_reward_model
from lfl_nodes.core.ppo import PPOConfig
from lfl_nodes.core.reward_model import reward_net
from lfl_nodes.core.trex import TrexConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "lfl_nodes" / "config"


def tiny(**learner) -> ExperimentConfig:
    return ExperimentConfig(
        learner=PPOConfig(env_id="Pendulum-v1", num_envs=2, num_steps=128, num_minibatches=2, update_epochs=2, seed=0,
                          **learner),
        observed=[1, 2, 3], learner_run_updates=8, observer_updates=1, eval_episodes=1, arms=("lfl", "clone_reward"),
        algorithm1=Algorithm1Config(policy_steps=10, reward_init_steps=10, consistency_steps=10),
        trex=TrexConfig(pairs=40, steps=5, ensemble=2), corr_segments=20, corr_episodes=1, corr_heldout=1)  # fmt: skip


def test_a_shared_learner_run_gives_the_experiment_it_would_have_run_itself():
    cfg = tiny()
    own = run_experiment(cfg, progress=lambda m: None)
    run = run_learner(cfg, progress=lambda m: None, keep={0, 1, 2, 3, 4})
    shared = run_experiment(cfg, progress=lambda m: None, learner=run)
    for key in ("scores", "normalized", "curves", "kl_true", "kl_fitted", "reward_corr"):
        assert shared[key] == own[key], key
    # Another Algorithm 1 on the same run: same learner key, so the run serves it too.
    other = replace(cfg, algorithm1=replace(cfg.algorithm1, consistency_steps=20))
    assert learner_key(other) == learner_key(cfg)
    assert run_experiment(other, progress=lambda m: None, learner=run)["scores"]["bc"] == own["scores"]["bc"]
    with pytest.raises(ValueError, match="another experiment"):
        run_experiment(replace(cfg, learner=replace(cfg.learner, seed=1)), progress=lambda m: None, learner=run)
    narrow = run_learner(replace(cfg, corr_heldout=0), progress=lambda m: None)  # keeps no held-out policy
    with pytest.raises(ValueError, match=r"did not keep updates \[0\]"):
        run_experiment(cfg, progress=lambda m: None, learner=narrow)


def test_every_published_env_of_a_policy_reaches_algorithm_1():
    one = run_learner(tiny(), progress=lambda m: None)
    both = run_learner(tiny(publish_envs="all"), progress=lambda m: None)
    for k in (1, 2, 3):
        assert len(both.trajectories[k].actions) == 2 * len(one.trajectories[k].actions) == 2 * 128
        np.testing.assert_array_equal(both.trajectories[k].observations[:128], one.trajectories[k].observations)


def test_the_residual_reward_is_the_lfl_reward_minus_its_initialisation():
    run = run_learner(tiny(), progress=lambda m: None)
    trajs = [run.trajectories[k] for k in (1, 2, 3)]
    cfg = Algorithm1Config(policy_steps=10, reward_init_steps=10, consistency_steps=10)
    paper, residual = fit_reward(trajs, cfg), fit_reward(trajs, replace(cfg, residual=True))
    assert residual.architecture["residual"] is True and paper.architecture["residual"] is False
    clone = clone_reward_model(paper, trajs, cfg.alpha_m, -1.0)  # alpha_m ln pi_phi, the initialisation
    f_paper, f_res, f_clone = (RewardFunction(m.reward_state, m.architecture, m.norm)
                               for m in (paper, residual, clone))  # fmt: skip
    t = trajs[-1]
    want = f_paper(t.observations, t.actions) - f_clone(t.observations, t.actions) / cfg.alpha_m
    np.testing.assert_allclose(f_res(t.observations, t.actions), want, rtol=1e-4, atol=1e-4)
    assert np.abs(want).max() > 1e-3  # step 4 changed the reward
    # Nothing changed by step 4, nothing left: the residual of a reward that was not fitted is 0.
    none = fit_reward(trajs, replace(cfg, residual=True, consistency_steps=0))
    f_none = RewardFunction(none.reward_state, none.architecture, none.norm)
    np.testing.assert_allclose(f_none(t.observations, t.actions), 0.0, atol=1e-6)
    # At residual_scale alpha_m: lfl's reward less clone_reward's (alpha_m ln pi_phi), what the
    # inversion adds beyond step 3.
    scaled = fit_reward(trajs, replace(cfg, residual=True, residual_scale=cfg.alpha_m))
    assert scaled.architecture["residual_scale"] == cfg.alpha_m and "residual_scale" not in paper.architecture
    f_scaled = RewardFunction(scaled.reward_state, scaled.architecture, scaled.norm)
    want = f_paper(t.observations, t.actions) - f_clone(t.observations, t.actions)
    np.testing.assert_allclose(f_scaled(t.observations, t.actions), want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="residual_scale must be"):
        reward_net({**scaled.architecture, "residual_scale": 0})
    with pytest.raises(ValueError, match="residual_scale must be"):
        replace(cfg, residual_scale=-1.0)
    with pytest.raises(ValueError, match="residual must be true or false"):
        reward_net({**residual.architecture, "residual": "yes"})
    assert isinstance(reward_net(residual.architecture).base.mean.W[0], torch.Tensor)


def record(seed: int, lfl: float, clone: float | None, bc: float, variant: str = "", machine: str | None = None,
           learner: float = 1.0) -> dict:  # fmt: skip
    """A saved seed as the bench writes it; ``learner``: the learner run's scores (same learner run: same value)."""
    norm = {"lfl": {"sampled": lfl + 0.5, "mean_action": lfl}, "bc": {"sampled": bc, "mean_action": bc}}
    if clone is not None:
        norm["clone_reward"] = {"sampled": clone + 0.5, "mean_action": clone}
    return {
        "config": {},
        "commit": "abc",
        "variant": variant,
        **({"machine": machine} if machine else {}),
        "result": {
            "seed": seed,
            "normalized": norm,
            "scores": {
                "bc": {"sampled": bc * 100, "mean_action": bc * 200},
                **{
                    p: {"sampled": learner, "mean_action": learner + i}
                    for i, p in enumerate(("learner_first", "learner_last"))
                },
            },  # fmt: skip
            "reward_corr": {"lfl": {"learner": 0.5, "all_per_step": 0.9}},
            "curves": {"lfl": [{"ln_std": -0.9}]},
        },
    }


def with_config(r: dict, spec: dict, variant: str | None, base_only: bool = False) -> dict:
    """``r`` with the config its bench would have saved: the variant's (None: the params file's)."""
    seed = r["result"]["seed"]
    if variant is None:
        cfg = experiment_from_params(ROOT / spec["params_file"], seed)
    else:
        cfg = ablations.variant_configs(spec, variant, seed + 1, base_only)[seed]
    return {**r, "config": json.loads(json.dumps(asdict(cfg)))}


def repo_spec_on_the_file_as_it_is() -> dict:
    """The repo's HalfCheetah ablation file with no variant's ``base``: every row measured against
    the params file as it is (the base mechanism has its own test)."""
    spec = ablations.load_ablations(CONFIG / "ablations" / "halfcheetah.yaml")
    for v in spec["variants"].values():
        v.pop("base", None)
    return spec


def table_rows(results: Path, spec: dict, saved: dict[str, list[dict]], env: str = "HalfCheetah-v5") -> dict:
    """Saves records as the benches do ({"table3_seeds[/superseded]" or "table3_ablations/<variant>":
    records}, each given its experiment's config unless it has one), writes the table and returns
    its rows by variant."""
    for d, recs in saved.items():
        variant = None if d.startswith("table3_seeds") else d.removeprefix("table3_ablations/")
        if variant is None:
            out = results / d.replace("table3_seeds", f"table3_seeds/{env}", 1)
        else:
            out = results / "table3_ablations" / env / variant
        out.mkdir(parents=True)
        for r in recs:
            r = r if r["config"] else with_config(r, spec, variant)
            (out / f"seed_{r['result']['seed']}.json").write_text(json.dumps(r))
    ablations.write_ablations([spec], results)
    return {r["variant"]: r for r in json.loads((results / "table3_ablations.json").read_text())["envs"][env]["rows"]}


def test_the_ablation_table_compares_with_the_baselines_clone_only_where_the_clone_is_the_same(tmp_path):
    spec = repo_spec_on_the_file_as_it_is()
    spec["_path"] = "ablations/halfcheetah.yaml"
    env = "HalfCheetah-v5"
    saved = {"table3_seeds": [record(s, 0.6 + s / 10, 0.7, 0.8) for s in range(3)],
             "table3_ablations/state_head": [record(s, 0.9 + s / 10, None, 0.8) for s in range(3)],  # same clone
             "table3_ablations/residual": [record(s, 0.9, None, 0.5) for s in range(3)],  # another clone
             "table3_ablations/soft_observer": [record(s, 0.9, 0.85, 0.8) for s in range(3)]}  # fmt: skip
    rows = table_rows(tmp_path, spec, saved)
    assert list(rows) == ["baseline", "state_head", "residual", "soft_observer"]
    not_run = json.loads((tmp_path / "table3_ablations.json").read_text())["envs"][env]["not_run"]
    assert [r["variant"] for r in not_run] == [v for v in spec["variants"] if v not in rows]  # the file's order
    assert rows["state_head"]["clone_reward_source"] == "baseline (same clone)"
    assert rows["state_head"]["clone_reward_mean_action"]["per_seed"] == [0.7, 0.7, 0.7]
    assert rows["state_head"]["delta_vs_baseline_mean_action"]["per_seed"] == pytest.approx([0.3, 0.3, 0.3])
    assert rows["state_head"]["lfl_beats_clone_both_modes"] is True
    assert rows["residual"]["clone_reward_source"] == "none" and not rows["residual"]["lfl_beats_clone_both_modes"]
    assert rows["soft_observer"]["clone_reward_source"] == "own"
    assert rows["soft_observer"]["p_lfl_gt_clone_mean_action"] == 1.0
    md = (tmp_path / "table3_ablations.md").read_text()
    assert "`observer.neural_state_head=128`" in md and "0.70 [0.70, 0.70] (b)" in md
    assert f"Not run yet on {env}: `all_envs` (`learner.publish_envs=all`)" in md
    # what the file says was decided from a row is printed beside its reason
    assert f"- `residual` (**{spec['variants']['residual']['verdict']}**): " in md


def test_a_variant_is_compared_with_the_baseline_run_on_the_same_learner_run(tmp_path):
    spec = repo_spec_on_the_file_as_it_is()
    spec["_path"] = "ablations/halfcheetah.yaml"
    control = next(n for n, v in spec["variants"].items() if v.get("control"))
    intel, amd = "vm (2 cores, Intel(R) Xeon(R) Processor, Python 3.12.1)", "vm (2 cores, AMD EPYC, Python 3.12.1)"
    saved = {"table3_seeds": [record(s, 0.6, 0.7, 0.8, machine=intel, learner=1.0) for s in range(3)],
             f"table3_ablations/{control}": [record(s, 0.2, 0.3, 0.4, machine=amd, learner=2.0) for s in range(3)],
             "table3_ablations/soft_observer": [record(s, 0.5, 0.1, 0.4, machine=amd, learner=2.0) for s in range(3)],
             "table3_ablations/state_head": [record(s, 0.9, None, 0.4, machine=amd, learner=2.0) for s in range(2)],
             # the same CPU, but a learner that trained otherwise (another commit): no reference
             "table3_ablations/trust_region_5": [record(s, 0.9, None, 0.4, machine=amd, learner=3.0)
                                                 for s in range(3)]}  # fmt: skip
    rows = table_rows(tmp_path, spec, saved)
    # Against the control's lfl (0.2) on the same learner run, not Table 3's (0.6) on another.
    assert rows["soft_observer"]["delta_vs_baseline_mean_action"]["per_seed"] == pytest.approx([0.3, 0.3, 0.3])
    assert rows["soft_observer"]["delta_vs_baseline_mean_action"]["ci"] == pytest.approx([0.3, 0.3])
    assert rows["soft_observer"]["cpus"] == ["AMD EPYC"]
    # The control's clone is the reference's clone where the clone is the same: (b) from the control.
    assert rows["state_head"]["clone_reward_source"] == "baseline (same clone)"
    assert rows["state_head"]["clone_reward_mean_action"]["per_seed"] == [0.3, 0.3]
    assert "delta_vs_baseline_mean_action" not in rows[control]  # not compared with itself
    assert "delta_vs_baseline_mean_action" not in rows["trust_region_5"]
    assert rows["trust_region_5"]["clone_reward_source"] == "none"
    md = (tmp_path / "table3_ablations.md").read_text()
    assert "| AMD EPYC |" in md and "| Intel(R) Xeon(R) Processor |" in md
    assert "| +0.30 [+0.30, +0.30] |" in md


def test_one_table_has_a_section_per_ablation_file_and_refuses_two_files_for_one_env(tmp_path):
    specs = []
    for name in ("halfcheetah", "reacher"):
        spec = ablations.load_ablations(CONFIG / "ablations" / f"{name}.yaml")
        specs.append(spec | {"_path": f"ablations/{name}.yaml"})
    saved = {"HalfCheetah-v5": record(0, 0.6, 0.7, 0.8), "Reacher-v5": record(0, 0.2, 0.3, 0.4)}
    for env, r in saved.items():
        (tmp_path / "table3_seeds" / env).mkdir(parents=True)
        (tmp_path / "table3_seeds" / env / "seed_0.json").write_text(json.dumps(r))
    ablations.write_ablations(specs, tmp_path)
    envs = json.loads((tmp_path / "table3_ablations.json").read_text())["envs"]
    assert list(envs) == ["HalfCheetah-v5", "Reacher-v5"]
    assert envs["Reacher-v5"]["rows"][0]["lfl_mean_action"]["per_seed"] == [0.2]
    assert envs["Reacher-v5"]["ablation_file"] == "ablations/reacher.yaml"
    md = (tmp_path / "table3_ablations.md").read_text()
    assert md.index("## HalfCheetah-v5") < md.index("`scripts/bench_ablations ablations/reacher.yaml`")
    with pytest.raises(SystemExit, match="two ablation files for one env"):
        ablations.write_ablations([specs[1], specs[1]], tmp_path)


def test_a_file_given_replaces_the_repos_file_for_its_env_and_a_variant_may_not_change_the_env(tmp_path):
    scratch = tmp_path / "quick.yaml"
    scratch.write_text("params_file: lfl_nodes/config/mujoco_halfcheetah.yaml\n"
                       "variants:\n  quick: {set: {observer_policy.num_updates: 2}}\n")  # fmt: skip
    spec, specs = ablations.table_specs(str(scratch))
    assert spec["_path"] == str(scratch.resolve()) and spec in specs
    envs = [ablations.ablation_env(s) for s in specs]
    assert envs.count("HalfCheetah-v5") == 1 and "Reacher-v5" in envs
    assert ablations.table_specs(str(CONFIG / "ablations" / "reacher.yaml"))[0]["_path"] == (
        "lfl_nodes/config/ablations/reacher.yaml")  # fmt: skip
    scratch.write_text("params_file: lfl_nodes/config/mujoco_halfcheetah.yaml\n"
                       "variants:\n  other: {set: {learner.env_id: Hopper-v5, observer.env_id: Hopper-v5,"
                       " observer_policy.env_id: Hopper-v5}}\n"
                       "  same: {set: {observer_policy.num_updates: 2}}\n")  # fmt: skip
    with pytest.raises(SystemExit, match="different envs"):
        ablations.table_specs(str(scratch))


def test_every_ablation_file_names_real_parameters_and_arms():
    specs = [ablations.load_ablations(p) | {"_path": p.name} for p in sorted((CONFIG / "ablations").glob("*.yaml"))]
    ablations.one_file_per_env(specs)  # one file per env
    for spec in specs:
        path = Path(spec["_path"])
        for name in spec["variants"]:
            (cfg,) = ablations.variant_configs(spec, name, 1)  # refuses a parameter no node has
            (base,) = ablations.variant_configs(spec, name, 1, base_only=True)  # what it is compared with
            control = spec["variants"][name].get("control", False)
            assert cfg.arms[0] == "lfl" and (cfg != base) != control, (path.name, name)  # a set changes something


def test_a_bad_ablation_file_is_refused_with_its_name(tmp_path):
    p = tmp_path / "a.yaml"
    for text in (
        "variants: [1]\n",
        "params_file: x\nvariants:\n  v: {arms: [bogus]}\n",
        "params_file: [\n",
        "params_file: x\nvariants:\n  v: {set: {}}\n",
        "params_file: x\nvariants:\n  v: {set: {a: 1}, verdict: [lost]}\n",
    ):
        p.write_text(text)
        with pytest.raises(SystemExit, match=str(p)):
            ablations.load_ablations(p)


def test_a_variant_measured_on_an_earlier_base_is_compared_with_that_base_and_a_stale_one_with_nothing(tmp_path):
    """After a setting of the params file changes, a variant measured before says so (``base``) and is
    compared with runs of that base (here a superseded Table 3 seed); a variant whose saved seeds are
    not what the files now give is marked stale and gets no paired difference."""
    params = "lfl_nodes/config/mujoco_halfcheetah.yaml"
    other = not experiment_from_params(ROOT / params, 0).observer.norm_reward  # the file before it changed
    scaled, head = {"observer_policy.norm_reward": other}, {"observer.neural_state_head": 128}
    spec = {"params_file": params, "seeds": 2, "_path": "x.yaml",
            "variants": {"state_head": {"set": head, "arms": ["lfl"]},
                         "state_head_on_scaled": {"base": scaled, "set": head, "arms": ["lfl"]}}}  # fmt: skip
    earlier = [with_config(record(s, 0.4, 0.5, 0.8), spec, "state_head_on_scaled", base_only=True) for s in range(2)]
    saved = {"table3_seeds": [record(s, 0.6, 0.7, 0.8) for s in range(2)],
             "table3_seeds/superseded": earlier,
             "table3_ablations/state_head_on_scaled": [record(s, 0.9, None, 0.8) for s in range(2)],
             "table3_ablations/state_head": [with_config(record(s, 0.9, None, 0.8), spec, "state_head_on_scaled")
                                             for s in range(2)]}  # fmt: skip
    rows = table_rows(tmp_path, spec, saved)
    on = rows["state_head_on_scaled"]
    assert on["delta_vs_baseline_mean_action"]["per_seed"] == pytest.approx([0.5, 0.5])  # 0.9 - 0.4, not - 0.6
    assert on["stale"] == [] and on["base"] == scaled
    assert rows["state_head"]["stale"] == ["observer.norm_reward"]
    assert "delta_vs_baseline_mean_action" not in rows["state_head"]
    # A control rerun since keeps its earlier runs under superseded/: still the reference they were.
    shutil.rmtree(tmp_path / "table3_seeds" / "HalfCheetah-v5" / "superseded")
    control = tmp_path / "table3_ablations" / "HalfCheetah-v5" / "unscaled_control" / "superseded"
    control.mkdir(parents=True)
    for r in earlier:
        (control / f"seed_{r['result']['seed']}_abc.json").write_text(json.dumps(r))
    spec["variants"]["unscaled_control"] = {"base": scaled, "set": {}, "control": True, "arms": ["lfl"]}
    ablations.write_ablations([spec], tmp_path)
    data = json.loads((tmp_path / "table3_ablations.json").read_text())["envs"]["HalfCheetah-v5"]
    on = next(r for r in data["rows"] if r["variant"] == "state_head_on_scaled")
    assert on["delta_vs_baseline_mean_action"]["per_seed"] == pytest.approx([0.5, 0.5])
    md = (tmp_path / "table3_ablations.md").read_text()
    assert "| state_head (stale) |" in md and f"on `observer_policy.norm_reward={other}`" in md
    assert "`state_head` (observer.norm_reward)" in md
