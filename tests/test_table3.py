"""Table 3's parts: the T-REX-time rival, the controls, the reward-correlation metric and the
aggregates (IQM, bootstrap CI, probability of improvement) the benchmark reports."""

import json

import numpy as np
import pytest
import torch

from lfl_nodes.bench import table3
from lfl_nodes.bench.experiment import ARMS, MODES
from lfl_nodes.core.algorithm1 import Algorithm1Config, fit_reward
from lfl_nodes.core.controls import clone_reward_model, zero_reward
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.observer import reward_function
from lfl_nodes.core.policy import zero_action_return
from lfl_nodes.core.ppo import GaussianActor
from lfl_nodes.core.reward_model import RewardFunction
from lfl_nodes.core.reward_quality import draw_segments, return_correlation, segment_returns
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.trex import TrexConfig, fit_trex, preference_pairs


def progress_episodes(level: float, n: int, T: int, rng) -> list[dict]:
    """Episodes whose first state coordinate centres on ``level``; the true reward is that coordinate."""
    out = []
    for _ in range(n):
        s = rng.normal(0, 1, (T + 1, 3)).astype(np.float32)
        s[:, 0] = rng.normal(level, 0.5, T + 1)
        out.append({"observations": s[:-1], "next_observations": s[1:], "actions": np.zeros((T, 1), np.float32),
                    "rewards": s[:-1, 0].astype(np.float64), "terminated": False})  # fmt: skip
    return out


def as_trajectory(episodes: list[dict], k: int) -> Trajectory:
    o = np.concatenate([e["observations"] for e in episodes])
    ends = np.zeros(len(o), bool)
    ends[np.cumsum([len(e["rewards"]) for e in episodes]) - 1] = True
    return Trajectory(o, np.concatenate([e["next_observations"] for e in episodes]),
                      np.concatenate([e["actions"] for e in episodes]), np.zeros(len(o), bool), ends,
                      policy_index=k)  # fmt: skip


def identity_clone(obs_dim=3, act_dim=1):
    norm = RunningMeanStd(obs_dim)
    norm.mean, norm.var = np.zeros(obs_dim), np.ones(obs_dim)
    with torch.random.fork_rng(devices=[]):
        return GaussianActor(obs_dim, act_dim).state_dict(), norm


def test_trex_time_recovers_a_reward_that_rises_with_the_learners_progress():
    rng = np.random.default_rng(0)
    # Six observed policies, each better (on s[0]) than the one before, as a learner improves.
    trajs = [as_trajectory(progress_episodes(0.3 * k, 4, 100, rng), k) for k in range(6)]
    model = fit_trex(trajs, TrexConfig(pairs=600, steps=300, batch_pairs=32, learning_rate=1e-3, ensemble=3),
                     clone=identity_clone())  # fmt: skip
    assert model.architecture["kind"] == "trex_state" and model.losses["held_out_accuracy"] > 0.7
    # Held out: policies in between and beyond the observed ones, fixed-length segments.
    held = [e for lv in (0.15, 0.75, 1.35, 1.8) for e in progress_episodes(lv, 3, 100, rng)]
    segs = draw_segments(held, 100, 50, 50, np.random.default_rng(1))
    assert return_correlation(held, segs, reward_function(model)) > 0.9
    # Its reward is standardised over the observed states, and rewards states, not actions.
    fn = reward_function(model)
    states = np.concatenate([t.observations for t in trajs])
    r = fn(states, np.zeros((len(states), 1), np.float32))
    assert abs(r.mean()) < 1e-3 and r.std() == pytest.approx(1.0, rel=1e-3)
    assert np.array_equal(fn(states[:5], np.ones((5, 1), np.float32)), fn(states[:5], np.zeros((5, 1), np.float32)))


def test_algorithm1s_ranking_term_makes_later_policies_snippets_earn_more():
    rng = np.random.default_rng(0)

    def episodes(level, n):  # the learner's actions are noise: only its states show its progress
        out = progress_episodes(level, n, 100, rng)
        for e in out:
            e["actions"] = rng.normal(0, 1, (100, 1)).astype(np.float32)
        return out

    trajs = [as_trajectory(episodes(0.3 * k, 6), k) for k in range(6)]
    held = [e for lv in (0.15, 0.75, 1.35, 1.8) for e in episodes(lv, 3)]
    segs = draw_segments(held, 100, 50, 50, np.random.default_rng(1))
    corr = {}
    for w in (0.0, 1.0):
        cfg = Algorithm1Config(policy_steps=150, reward_init_steps=150, consistency_steps=400, state_head=16,
                               rank_weight=w, seed=0)  # fmt: skip
        model = fit_reward(trajs, cfg)
        corr[w] = return_correlation(held, segs, reward_function(model))
        assert ("rank" in model.losses) == (w > 0)
    assert corr[1.0] > 0.9 and corr[1.0] > corr[0.0] + 0.2, corr
    with pytest.raises(ValueError, match="rank_weight"):
        Algorithm1Config(rank_weight=-1.0)


def test_preference_pairs_prefer_the_later_policy_starting_no_earlier_in_its_episode():
    rng = np.random.default_rng(0)
    trajs = [as_trajectory(progress_episodes(k, 3, 40, rng), k) for k in range(3)]
    idx, mask = preference_pairs(trajs, 200, 10, np.random.default_rng(2))
    rows = np.cumsum([0] + [t.num_steps for t in trajs])
    policy = lambda row: int(np.searchsorted(rows, row, side="right") - 1)  # noqa: E731
    time_in_ep = lambda row: (row - rows[policy(row)]) % 40  # noqa: E731
    for (a, b), m in zip(idx, mask, strict=True):
        assert policy(a[0]) < policy(b[0]) and time_in_ep(b[0]) >= time_in_ep(a[0])
        L = int(m.sum())
        assert L == 10 and time_in_ep(a[L - 1]) == time_in_ep(a[0]) + L - 1  # within one episode
    # The first episode of a stream began before it was recorded: where a stream has no other, no pair.
    lone = Trajectory(np.zeros((30, 3), np.float32), np.zeros((30, 3), np.float32), np.zeros((30, 1), np.float32),
                      np.zeros(30, bool), np.r_[np.zeros(29, bool), True], policy_index=0)  # fmt: skip
    with pytest.raises(ValueError, match="at least 2 policies"):
        preference_pairs([lone], 5, 10, np.random.default_rng(0))


def test_the_correlation_metric_is_exact_for_a_reward_up_to_scale_and_potential_shaping():
    rng = np.random.default_rng(3)
    eps = []
    for _ in range(12):
        s = rng.normal(0, 1, (201, 2))
        a = rng.normal(0, 1, (200, 1))
        eps.append({"observations": s[:-1], "next_observations": s[1:], "actions": a,
                    "rewards": s[:-1, 0] + a[:, 0], "terminated": False})  # fmt: skip
    f = lambda s: 3.0 * np.sin(s[:, 1]) + s[:, 0] ** 2  # noqa: E731
    gamma = 0.9
    shaped = lambda s, a, s2: 2.0 * (s[:, 0] + a[:, 0]) + gamma * f(s2) - f(s)  # noqa: E731
    segs = draw_segments(eps, 100, 5, 150, np.random.default_rng(0))
    assert return_correlation(eps, segs, shaped, gamma, potential=f) == pytest.approx(1.0, abs=1e-12)
    pred = segment_returns(eps, segs, shaped, gamma, potential=f)
    np.testing.assert_allclose(pred, 2.0 * segment_returns(eps, segs, None, gamma), atol=1e-9)
    # Without the potential the shaping's ends stay in each segment's return.
    assert return_correlation(eps, segs, shaped, gamma) < 0.99
    # A reward off by a constant correlates through the segments' lengths; per step it does not.
    offset = lambda s, a, s2: s[:, 0] + a[:, 0] + 5.0  # noqa: E731
    assert return_correlation(eps, segs, offset, per_step=True) == pytest.approx(1.0, abs=1e-12)
    assert np.isnan(return_correlation(eps, segs, zero_reward))
    # Segments as long as the episodes are the episodes: over two, any reward would score +-1.
    whole = draw_segments(eps[:2], 100, 200, 400, np.random.default_rng(0))
    assert len(set(whole)) == 2 and np.isnan(return_correlation(eps[:2], whole, offset))


def test_the_clone_reward_is_alpha_m_times_the_clones_log_density():
    rng = np.random.default_rng(0)
    clone, norm = identity_clone(3, 2)
    trajs = [as_trajectory(progress_episodes(k, 2, 30, rng), k) for k in range(2)]
    for t in trajs:
        t.actions = rng.normal(0, 1, (t.num_steps, 2)).astype(np.float32)
    model = fit_trex(trajs, TrexConfig(pairs=20, steps=2, ensemble=2), clone=(clone, norm))
    control = clone_reward_model(model, trajs, alpha_m=0.7, absorbing_quantile=0.0)
    s, a = trajs[0].observations, trajs[0].actions
    actor = GaussianActor(3, 2)
    actor.load_state_dict(clone)
    with torch.no_grad():
        logp = actor.dist(torch.as_tensor(s)).log_prob(torch.as_tensor(a)).sum(-1).numpy()
    r_min = min(0.7 * logp.min(), 0.7 * float(np.min(_logp(actor, trajs[1]))))
    np.testing.assert_allclose(reward_function(control)(s, a), 0.7 * logp - r_min, rtol=1e-4, atol=1e-4)
    assert control.cloned_policy is model.cloned_policy and control.architecture["state_head"] == 0
    # Through a checkpoint header as any reward model: the kind decides the network.
    back = RewardFunction(control.reward_state, json.loads(json.dumps(control.architecture)), norm)
    np.testing.assert_allclose(back(s, a), reward_function(control)(s, a))
    with pytest.raises(ValueError, match="known: gaussian_log_density, state_mlp, trex_state"):
        RewardFunction({}, {"kind": "gail"}, norm)


def _logp(actor, t):
    with torch.no_grad():
        return actor.dist(torch.as_tensor(t.observations)).log_prob(torch.as_tensor(t.actions)).sum(-1).numpy()


def test_aggregates_are_the_fields_iqm_bootstrap_ci_and_probability_of_improvement():
    s = table3.summary([0.0, 1.0, 2.0, 3.0, 100.0])
    assert s["iqm"] == pytest.approx(2.0) and s["mean"] == pytest.approx(21.2)  # IQM drops the outlier
    assert s["ci"][0] <= s["iqm"] <= s["ci"][1] and s["ci"][1] > s["ci"][0]
    assert table3.summary([0.5])["ci"] == [0.5, 0.5]
    assert table3.prob_improvement([1, 2, 3], [0, 0, 0]) == 1.0
    assert table3.prob_improvement([1, 2], [1, 2]) == 0.5
    assert table3.prob_improvement([0, 3], [1, 2]) == 0.5


def fake_record(seed: int, lfl: float) -> dict:
    scores = {"learner_first": {"sampled": 0.0, "mean_action": 0.0}}
    scores |= {a: {"sampled": 10.0 * (i + 1) + seed, "mean_action": 5.0 * (i + 1)} for i, a in enumerate(ARMS)}
    scores["learner_last"] = {"sampled": 100.0, "mean_action": 50.0}
    scores["lfl"] = {"sampled": lfl, "mean_action": lfl / 2}
    norm = {a: {m: scores[a][m] / scores["learner_last"][m] for m in MODES} for a in ARMS}
    corr = {"lfl": {"all": 0.8, "learner": 0.7, "all_per_step": 0.5, "own": 0.9}, "trex_time": {"all": 0.4}}
    result = {"seed": seed, "scores": scores, "normalized": norm, "reward_corr": corr}
    return {"config": {"eval_episodes": 10, "eval_seed": 10_000}, "params_file": "p.yaml", "overrides": {},
            "commit": "abc1234", "result": result}  # fmt: skip


def test_table3_is_built_from_the_saved_seeds_with_the_output_contract(tmp_path):
    d = tmp_path / "table3_seeds" / "Hopper-v5"
    d.mkdir(parents=True)
    for seed, lfl in enumerate([120.0, 130.0, 90.0]):
        (d / f"seed_{seed}.json").write_text(json.dumps(fake_record(seed, lfl)))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{table3.README_BEGIN}\nold\n{table3.README_END}\nrest\n")
    table3.write_table3(tmp_path, readme)
    data = json.loads((tmp_path / "table3.json").read_text())
    env = data["envs"]["Hopper-v5"]
    assert env["seeds"] == 3 and set(env["arms"]) == set(ARMS) == set(env["normalized"])
    lfl = env["normalized"]["lfl"]["sampled"]
    assert lfl["per_seed"] == [1.2, 1.3, 0.9] and set(lfl) == {"per_seed", "mean", "std", "iqm", "ci"}
    assert env["reward_corr"] == pytest.approx({"lfl": 0.8, "trex_time": 0.4}) and env["params_file"] == "p.yaml"
    assert env["prob_improvement"]["zero_reward"] == 1.0  # mean action: lfl 0.9..1.3 against zero_reward's 0.3
    assert env["prob_improvement_sampled"]["bc"] == 1.0  # lfl 0.9..1.3 beats bc's 0.6..0.62 on every pair
    assert {"date", "commit"} <= set(data)
    # The learner's window against the zero action on the arms' own evaluation episodes.
    w, zero = env["learner_window"], zero_action_return("Hopper-v5", 10, 10_000)
    assert w["zero_action"] == zero and w["rising"] == {"sampled": [True] * 3, "mean_action": [True] * 3}
    assert w["last_above_zero_action"] == {"sampled": [100.0 > zero] * 3, "mean_action": [50.0 > zero] * 3}
    assert w["zero_action_normalized"]["mean_action"]["per_seed"] == pytest.approx([zero / 50.0] * 3)
    assert (tmp_path / "table3.png").exists() and (tmp_path / "table3_Hopper-v5.png").exists()
    md = (tmp_path / "table3.md").read_text()
    assert "## Hopper-v5: 3 seeds" in md and "Not run yet: HalfCheetah" in md
    assert "**Stale**: seed(s) 0, 1, 2" in md  # p.yaml is no params file here: nothing vouches for them
    assert "lfl mean-action IQM > 1: yes" in md and "lfl reward correlation >= 0.9: **no**" in md
    assert f"| zero_action | {zero:.1f} |" in md and "its last observed policy is above the zero action's" in md
    text = readme.read_text()
    assert "old" not in text and text.startswith("intro\n") and text.endswith("rest\n")
    row = "Hopper-v5.md) | -0.99 +- 0.78 | 3 (3 stale) | 1.13 | 1.13 | trex_time 0.40 | 0.80 (0.50) / 0.40 (nan) |"
    assert (
        row in text
        and "| [Ant-v5](docs/results/analysis_Ant-v5.md) | 1.53 +- 0.60 | 0 | not run in Table 3 yet" in text
    )


def test_a_seed_from_before_its_params_file_changed_is_marked_stale(tmp_path):
    """A saved seed stands for its params file only while the file still gives its experiment: one
    run before a setting changed is named stale (with the fields), in the JSON, markdown and README."""
    from dataclasses import asdict

    from lfl_nodes.bench.experiment import experiment_from_params

    params = "lfl_nodes/config/mujoco_hopper.yaml"
    d = tmp_path / "table3_seeds" / "Hopper-v5"
    d.mkdir(parents=True)
    for seed in (0, 1):
        record = fake_record(seed, 120.0)
        record["config"] = json.loads(json.dumps(asdict(experiment_from_params(table3.repo_root() / params, seed))))
        record["params_file"] = params
        if seed == 1:  # run before the observer's reward scaling was switched
            record["config"]["observer"]["norm_reward"] = not record["config"]["observer"]["norm_reward"]
        (d / f"seed_{seed}.json").write_text(json.dumps(record))
    readme = tmp_path / "README.md"
    readme.write_text(f"{table3.README_BEGIN}\n{table3.README_END}\n")
    table3.write_table3(tmp_path, readme)
    env = json.loads((tmp_path / "table3.json").read_text())["envs"]["Hopper-v5"]
    md = (tmp_path / "table3.md").read_text()
    assert f"Seed(s) 1 are not counted: they ran an experiment that is not `{params}`" in md
    assert "at this commit (observer.norm_reward); rerunning" in md and "## Hopper-v5: 1 seed (paper" in md
    assert "| 1 (of 2) |" in readme.read_text()  # never a mix of two experiments
    assert env["seeds"] == 1 and env["stale_excluded"] == {"1": ["observer.norm_reward"]}
    assert env["stale_seeds"] == {}
    (d / "seed_1.json").unlink()
    table3.write_table3(tmp_path, None)
    assert json.loads((tmp_path / "table3.json").read_text())["envs"]["Hopper-v5"]["stale_seeds"] == {}
    # A seed run with --set is the file's experiment with those overrides, and not the file's without.
    record = json.loads((d / "seed_0.json").read_text())
    record["config"] = json.loads(
        json.dumps(asdict(experiment_from_params(table3.repo_root() / params, 0, {"observer_policy.num_updates": 3})))
    )
    for overrides, stale in (
        ({}, {"0": ["observer_updates", "observer.num_updates"]}),
        ({"observer_policy.num_updates": 3}, {}),
    ):
        (d / "seed_0.json").write_text(json.dumps(record | {"overrides": overrides}))
        table3.write_table3(tmp_path, None)
        assert json.loads((tmp_path / "table3.json").read_text())["envs"]["Hopper-v5"]["stale_seeds"] == stale
    # A seed whose params file cannot be read is never taken for the file's experiment.
    record = json.loads((d / "seed_0.json").read_text()) | {"params_file": "gone.yaml"}
    (d / "seed_0.json").write_text(json.dumps(record))
    table3.write_table3(tmp_path, None)
    (why,) = json.loads((tmp_path / "table3.json").read_text())["envs"]["Hopper-v5"]["stale_seeds"]["0"]
    assert "gone.yaml" in why and "not found" in why


def test_a_correlation_over_two_whole_episodes_is_reported_as_undefined():
    corr = {"lfl": {"all": 0.9, "own": -1.0, "own_per_step": 1.0}, "trex_time": {"all": float("nan"), "own": 0.5}}

    def record(env: str, corr_min: int = 50, episodes: int = 2) -> dict:
        config = {"learner": {"env_id": env}, "corr_min": corr_min, "corr_episodes": episodes}
        return {"config": config, "result": {"reward_corr": corr}}

    # Reacher's episodes are 50 steps: every segment of 50 or more is one of the 2 whole episodes.
    reacher = table3.corr_detail(record("Reacher-v5"))
    assert reacher == {"lfl": {"all": 0.9, "own": None, "own_per_step": None}, "trex_time": {"all": None, "own": None}}
    # HalfCheetah's 1000-step episodes give distinct segments, and so do 3 whole episodes.
    assert table3.corr_detail(record("HalfCheetah-v5"))["lfl"] == corr["lfl"]
    assert table3.corr_detail(record("Reacher-v5", episodes=3))["lfl"] == corr["lfl"]
