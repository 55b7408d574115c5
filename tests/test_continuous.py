"""Continuous-control core on small configs: PPO, recording, neural Algorithm 1, reward model I/O."""

import math
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from lfl_nodes.bench.experiment import ARMS, MODES, PPO_ARMS, ExperimentConfig, run_experiment
from lfl_nodes.core import ppo
from lfl_nodes.core.algorithm1 import (
    Algorithm1Config,
    DriftGaussian,
    FitCancelled,
    RewardFunction,
    clone_policy,
    fit_policies,
    fit_reward,
)
from lfl_nodes.core.checkpoint import decode_tensors, encode_tensors, sha256
from lfl_nodes.core.normalization import ReturnScaler, RunningMeanStd
from lfl_nodes.core.policy import evaluate_both
from lfl_nodes.core.ppo import GaussianActor, PPOConfig, evaluate, gae, train
from lfl_nodes.core.shaping import _states_and_successors
from lfl_nodes.core.trajectory import Trajectory
from lfl_nodes.core.trex import TrexConfig

SMALL = dict(num_envs=4, num_steps=512, num_minibatches=8, update_epochs=10)


def test_ppo_improves_on_a_cheap_task():
    cfg = PPOConfig(env_id="InvertedPendulum-v5", num_updates=8, seed=0, **SMALL)
    updates = list(train(cfg))
    first, last = updates[0].policy, updates[-1].after
    j0 = evaluate(first.actor, first.norm, cfg.env_id, episodes=5)[0]
    j1 = evaluate(last.actor, last.norm, cfg.env_id, episodes=5)[0]
    assert j1 > j0 + 15, (j0, j1)


def test_gae_bootstraps_through_a_truncation_and_never_through_a_termination():
    # Env 0 is truncated at step 1, env 1 terminates there; every successor is worth 10.
    R, V, V2 = np.ones((3, 2), np.float32), np.zeros((3, 2), np.float32), np.full((3, 2), 10.0, np.float32)
    term, trunc = np.zeros((3, 2), bool), np.zeros((3, 2), bool)
    trunc[1, 0] = term[1, 1] = True
    adv = gae(R, V, V2, term, trunc, gamma=0.9, lam=0.5)
    # delta = 1 + 0.9 * 10 = 10 except where terminated (1); the sum stops at either end, so the
    # step before an end adds gamma lambda = 0.45 of the end's delta only.
    np.testing.assert_allclose(adv, [[10 + 0.45 * 10, 10 + 0.45 * 1], [10, 1], [10, 10]], rtol=1e-6)


def test_ppo_is_deterministic_for_a_seed():
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=2, seed=3, **SMALL)
    a, b = list(train(cfg)), list(train(cfg))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.trajectory.actions, y.trajectory.actions)
        assert all(torch.equal(x.after.actor[k], y.after.actor[k]) for k in x.after.actor)


def test_reward_scaling_divides_by_the_std_of_discounted_returns_that_reset_at_episode_ends():
    rng = np.random.default_rng(0)
    r1, r2 = rng.normal(3.0, 1.0, (6, 2)), rng.normal(3.0, 1.0, (5, 2))
    d1, d2 = np.zeros((6, 2), bool), np.zeros((5, 2), bool)
    d1[2, 0] = d2[1, 1] = True
    scaler = ReturnScaler(2, gamma=0.9)
    out1, out2 = scaler(r1, d1), scaler(r2, d2)
    # The discounted returns written out: env 0's resets after step 2, env 1's runs on across the calls.
    rets, g = [], np.zeros(2)
    for r, d in zip(np.concatenate([r1, r2]), np.concatenate([d1, d2]), strict=True):
        g = 0.9 * g + r
        rets.append(g.copy())
        g[d] = 0.0
    rets = np.array(rets)
    np.testing.assert_allclose(rets[3, 0], r1[3, 0])
    np.testing.assert_allclose(out1, r1 / rets[:6].std(), rtol=1e-3)
    np.testing.assert_allclose(out2, r2 / rets.std(), rtol=1e-3)
    big = ReturnScaler(1, gamma=0.0)
    big(np.tile([[1.0], [2.0]], (5000, 1)), np.zeros((10000, 1), bool))  # std 0.5
    assert big(np.array([[1000.0]]), np.zeros((1, 1), bool))[0, 0] == 10.0  # 1000 / ~10 std, clipped
    # A new reward model (source) starts afresh: as a new scaler would, not from the old statistics.
    np.testing.assert_array_equal(scaler(r2, d2, source=2), ReturnScaler(2, gamma=0.9)(r2, d2))


def test_reward_scaling_changes_what_ppo_learns_from_and_not_what_it_records():
    runs = [list(train(PPOConfig(env_id="Pendulum-v1", num_updates=2, seed=3, norm_reward=on, **SMALL)))
            for on in (False, True)]  # fmt: skip
    plain, scaled = runs
    assert np.array_equal(plain[0].trajectory.actions, scaled[0].trajectory.actions)  # policy 0 is the same
    assert plain[0].episode_returns == scaled[0].episode_returns  # true returns are reported
    assert not all(torch.equal(plain[0].after.actor[k], scaled[0].after.actor[k]) for k in plain[0].after.actor)
    # Pendulum's returns are in the hundreds; scaled, its value targets are a few units.
    assert scaled[1].losses["value_loss"] < plain[1].losses["value_loss"] / 20, (plain[1].losses, scaled[1].losses)
    assert "reward_std" not in plain[1].losses and scaled[1].losses["reward_std"] > 1.0  # returns in the hundreds


def test_ppo_scales_with_every_episode_end_and_restarts_for_a_new_reward_model(monkeypatch):
    calls = []

    class Recording(ReturnScaler):
        def __call__(self, rewards, dones, source=None):
            calls.append((dones.copy(), source))
            return super().__call__(rewards, dones, source)

    class Versioned:  # a reward model that the observer replaces after the first rollout
        version = 1

        def __call__(self, obs, act, next_obs):
            return -np.square(act).sum(1)

    reward = Versioned()
    monkeypatch.setattr(ppo, "ReturnScaler", Recording)
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=2, seed=3, norm_reward=True, **SMALL)
    for _ in train(cfg, reward_fn=reward):
        reward.version = 2
    assert [source for _, source in calls] == [1, 2]
    dones = calls[0][0]
    assert dones.shape == (SMALL["num_steps"], SMALL["num_envs"])
    assert dones[199].all() and dones[399].all() and dones.sum() == 2 * SMALL["num_envs"]  # Pendulum truncates at 200


def test_init_log_std_sets_the_first_policys_std_and_a_cloned_actor_keeps_its_own():
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=1, seed=3, init_log_std=-1.0, **SMALL)
    first = next(train(cfg)).policy
    assert torch.equal(first.actor["log_std"], torch.full((1,), -1.0))
    clone = {k: v.clone() for k, v in first.actor.items()}
    clone["log_std"].fill_(0.3)
    assert torch.equal(next(train(cfg, init_actor=clone)).policy.actor["log_std"], clone["log_std"])
    for bad in (float("nan"), -10.0, 3.0):
        with pytest.raises(ValueError, match="init_log_std must be in"):
            PPOConfig(env_id="Pendulum-v1", init_log_std=bad)


def test_a_learner_stopped_early_is_the_prefix_of_its_planned_run():
    """anneal_updates: the decay spans the planned run, so stopping after 2 of 4 planned updates gives
    exactly the first 2 updates of the 4-update run (and not a run that decays to 0 in 2)."""
    planned = [u.after.actor for u in train(PPOConfig(env_id="Pendulum-v1", num_updates=4, seed=3, **SMALL))][:2]
    stopped = [u.after.actor for u in train(PPOConfig(env_id="Pendulum-v1", num_updates=2, anneal_updates=4, seed=3,
                                                      **SMALL))]  # fmt: skip
    short = [u.after.actor for u in train(PPOConfig(env_id="Pendulum-v1", num_updates=2, seed=3, **SMALL))]
    for x, y in zip(planned, stopped, strict=True):
        assert all(torch.equal(x[k], y[k]) for k in x)
    assert not all(torch.equal(planned[1][k], short[1][k]) for k in short[1])
    with pytest.raises(ValueError, match="anneal_updates"):
        next(train(PPOConfig(env_id="Pendulum-v1", num_updates=3, anneal_updates=2, **SMALL)))


def test_evaluating_between_updates_leaves_the_training_run_unchanged():
    """The learner node evaluates each published policy mid-run; that must not change what it learns."""
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=3, seed=3, **SMALL)
    plain = [u.after.actor for u in train(cfg)]
    evaluated = []
    for u in train(cfg):
        evaluate(u.after.actor, u.after.norm, cfg.env_id, 2, 7)
        evaluated.append(u.after.actor)
    for x, y in zip(plain, evaluated, strict=True):
        assert all(torch.equal(x[k], y[k]) for k in x)


def test_evaluating_both_modes_at_once_gives_the_numbers_of_two_evaluations():
    """evaluate_both steps sampled and mean-action episodes in one vector env; Hopper's episodes end
    at different steps, so a mode whose episodes are done keeps stepping beside the other."""
    torch.manual_seed(0)
    actor = GaussianActor(11, 3, 64).state_dict()
    norm = RunningMeanStd.of(np.zeros(11), np.ones(11), 1.0)
    both = evaluate_both(actor, norm, "Hopper-v5", 3, 7)
    assert (both.sampled, both.sampled_std) == evaluate(actor, norm, "Hopper-v5", 3, 7)
    assert both.mean_action == evaluate(actor, norm, "Hopper-v5", 3, 7, deterministic=True)[0]
    assert both.sampled != both.mean_action


def test_soft_objective_pays_entropy_and_a_frozen_std_stays_put():
    """soft_alpha: learning from r - alpha ln pi. On a zero reward that leaves only the entropy to
    gain, so ln std must rise; without it nothing drives ln std. learn_std=False keeps ln std exact.
    Neither changes the true return the first policy collects."""
    zero = lambda o, a, o2: np.zeros(len(o), np.float32)  # noqa: E731
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=3, seed=3, anneal=False, learning_rate=1e-3, **SMALL)
    soft, plain = (list(train(c, reward_fn=zero)) for c in (replace(cfg, soft_alpha=1.0), cfg))
    ln_std = [float(run[-1].after.actor["log_std"].mean()) for run in (soft, plain)]
    assert ln_std[0] > 0.05 and ln_std[0] > ln_std[1] + 0.05, ln_std
    assert soft[0].episode_returns and soft[0].episode_returns == plain[0].episode_returns
    frozen = list(train(replace(cfg, learn_std=False, soft_alpha=1.0), reward_fn=zero))
    start, end = frozen[0].policy.actor, frozen[-1].after.actor
    assert torch.equal(end["log_std"], start["log_std"])
    assert not torch.equal(end["mean.0.weight"], start["mean.0.weight"])  # the mean still learns
    with pytest.raises(ValueError, match="soft_alpha"):
        PPOConfig(soft_alpha=-0.1)


def test_critic_warmup_fits_the_critic_alone_then_the_actor_learns():
    """critic_warmup = 2 of 3 updates: the actor leaves the first two exactly as it started (the
    same rollouts as without warm-up, none of the actor's losses) while the critic's loss falls;
    the third update moves the actor. Without warm-up the first update already does."""
    cfg = PPOConfig(env_id="Pendulum-v1", num_updates=3, seed=3, anneal=False, learning_rate=1e-3, **SMALL)
    warm, plain = list(train(replace(cfg, critic_warmup=2))), list(train(cfg))
    start = warm[0].policy.actor
    for u in warm[:2]:
        assert all(torch.equal(u.after.actor[k], start[k]) for k in start)
        assert math.isnan(u.losses["policy_loss"]) and set(u.losses) == set(plain[0].losses)
    assert warm[0].episode_returns == plain[0].episode_returns
    assert warm[1].losses["value_loss"] < warm[0].losses["value_loss"]
    assert not torch.equal(warm[2].after.actor["mean.0.weight"], start["mean.0.weight"])
    assert not torch.equal(plain[0].after.actor["mean.0.weight"], start["mean.0.weight"])
    assert math.isfinite(warm[2].losses["policy_loss"])
    with pytest.raises(ValueError, match="critic_warmup"):
        PPOConfig(num_updates=3, critic_warmup=3)  # no actor update left


def test_recording_keeps_true_next_state_and_splits_termination_from_truncation():
    # Pendulum never terminates and is truncated at 200 steps.
    u = next(train(PPOConfig(env_id="Pendulum-v1", num_updates=1, seed=0, **SMALL)))
    t = u.trajectory.validate()
    assert t.num_steps == 512 and t.policy_index == 0 and not t.terminated.any()
    assert np.flatnonzero(t.truncated).tolist() == [199, 399]
    cont = ~t.truncated[:-1]
    assert np.array_equal(t.next_observations[:-1][cont], t.observations[1:][cont])  # s'_t = s_{t+1} inside
    for i in np.flatnonzero(t.truncated):  # across an episode end s' is the true last state, not the reset
        assert not np.allclose(t.next_observations[i], t.observations[i + 1])
        assert np.allclose(np.linalg.norm(t.next_observations[i][:2]), 1.0, atol=1e-5)  # (cos, sin) of a real state
    # InvertedPendulum terminates when it falls.
    u = next(train(PPOConfig(env_id="InvertedPendulum-v5", num_updates=1, seed=0, **SMALL)))
    t = u.trajectory
    assert t.terminated.any() and not (t.terminated & t.truncated).any()
    ends = np.flatnonzero(t.terminated[:-1])
    assert all(not np.allclose(t.next_observations[i], t.observations[i + 1]) for i in ends)
    assert t.obs_mean.shape == (4,) and t.obs_count > 0


def quadratic_bandit(seed, n=2048, alpha=0.7):
    """r(s, a) = -c/2 (a - m(s))^2, gamma = 0: pi_2 = SPI(pi_1) = N(m(s), alpha / c) exactly."""
    rng = np.random.default_rng(seed)
    c = 4.0
    m = lambda s: np.sin(2 * s[:, :1]) * 0.8  # noqa: E731
    s1 = rng.uniform(-1.5, 1.5, (n, 2)).astype(np.float32)
    s2 = rng.uniform(-1.5, 1.5, (n, 2)).astype(np.float32)
    a1 = rng.normal(0.0, 1.0, (n, 1)).astype(np.float32)  # pi_1: N(0, 1), whatever it is
    a2 = (m(s2) + rng.normal(0, np.sqrt(alpha / c), (n, 1))).astype(np.float32)
    z = np.zeros(n, bool)
    stats = dict(obs_mean=np.zeros(2), obs_var=np.ones(2), obs_count=1.0)
    d1 = Trajectory(s1, s1, a1, z, z, policy_index=0, **stats)
    d2 = Trajectory(s2, s2, a2, z, z, policy_index=1, **stats)
    return [d1, d2], m, c


def test_algorithm1_recovers_a_soft_improvements_reward_up_to_shaping():
    trajs, m, c = quadratic_bandit(0)
    cfg = Algorithm1Config(gamma=0.0, policy_steps=1500, reward_init_steps=1500, consistency_steps=500, seed=0)
    model = fit_reward(trajs, cfg)
    r = RewardFunction(model.reward_state, model.architecture, model.norm)
    s = np.repeat(np.linspace(-1.2, 1.2, 9)[:, None], 2, axis=1).astype(np.float32)
    grid = np.linspace(-1.5, 1.5, 61).astype(np.float32)
    errors, corrs = [], []
    for si in s:
        rec = r(np.repeat(si[None], 61, 0), grid[:, None])
        true = -c / 2 * (grid - m(si[None])[0, 0]) ** 2
        # Equal up to a function of s (gamma = 0: the shaping is a per-state offset) and the scale alpha_m/alpha.
        corrs.append(np.corrcoef(rec, true)[0, 1])
        errors.append(abs(grid[np.argmax(rec)] - m(si[None])[0, 0]))
    assert np.median(corrs) > 0.99 and np.min(corrs) > 0.95, corrs
    assert np.mean(errors) < 0.1 and np.max(errors) < 0.3, errors


def test_per_k_policies_are_distinct_fits():
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.standard_normal((3, 512, 4)), dtype=torch.float32)
    act = torch.stack([torch.full((512, 2), float(k)) for k in range(3)]) + 0.1 * torch.randn(3, 512, 2)
    pols = fit_policies(obs, act, torch.ones(3, 512), Algorithm1Config(policy_steps=300))
    states = [pols.member_state(k) for k in range(3)]
    assert not torch.allclose(states[0]["mean.4.bias"], states[1]["mean.4.bias"])
    states[0]["log_std"] += 1.0  # member states are copies: no aliasing between k
    assert not torch.equal(states[0]["log_std"], pols.member_state(0)["log_std"])
    means = [pols.mean_std(obs)[0][k].mean().item() for k in range(3)]
    assert means == sorted(means) and means[2] - means[0] > 1.5


def test_successor_states_are_found_in_the_shared_state_batch():
    rng = np.random.default_rng(0)
    obs, nxt = [], []
    for n, ends in ((50, [9, 30]), (40, [])):
        o = rng.standard_normal((n + 1, 3)).astype(np.float32)
        o2 = o[1:].copy()
        o2[ends] = rng.standard_normal((len(ends), 3))  # episode ends: s' is not the next row's s
        obs.append(o[:n])
        nxt.append(o2)
    states, index = _states_and_successors(obs, nxt)
    assert states.shape == (2, 50 + 3, 3) and index.shape == (2, 50)  # 50 rows + (2 ends + the last row)
    for k, o2 in enumerate(nxt):
        assert torch.equal(states[k][index[k, : len(o2)]], torch.as_tensor(o2))


@pytest.mark.parametrize("kw", [{}, {"state_head": 16}, {"reward_input": "state"}])
def test_reward_model_safetensors_round_trip_is_bit_identical(kw):
    trajs, _, _ = quadratic_bandit(1, n=256)
    cfg = Algorithm1Config(policy_steps=20, reward_init_steps=20, consistency_steps=20, **kw)
    model = fit_reward(trajs, cfg)
    assert any(k.startswith("state.") for k in model.reward_state) == bool(cfg.state_head)
    assert any(k.startswith("nets.") for k in model.reward_state) == (cfg.reward_input == "state")
    tensors = {k: v.numpy() for k, v in model.reward_state.items()}
    data = encode_tensors(tensors)
    back = decode_tensors(data, sha256(data), "model")
    assert encode_tensors(back) == data
    for k, v in tensors.items():
        assert back[k].tobytes() == v.tobytes()
    r1 = RewardFunction(model.reward_state, model.architecture, model.norm)
    r2 = RewardFunction({k: torch.as_tensor(v) for k, v in back.items()}, model.architecture, model.norm)
    s, a = trajs[0].observations[:50], trajs[0].actions[:50]
    assert np.array_equal(r1(s, a), r2(s, a))


def test_absorbing_state_reward_is_a_quantile_of_r_on_the_data():
    """absorbing_quantile q: every observed pair's reward minus the absorbing state's is >= 0 for q = 0,
    and half of them for the median; off (the paper), the reward is the network's own."""
    trajs, _, _ = quadratic_bandit(2, n=256)
    kw = dict(policy_steps=20, reward_init_steps=20, consistency_steps=20)
    s, a = trajs[0].observations, trajs[0].actions  # D_1: the pairs the consistency loss sees (K = 1)
    rewards = {}
    for q in (-1.0, 0.0, 0.5):
        model = fit_reward(trajs, Algorithm1Config(absorbing_quantile=q, **kw))
        rewards[q] = RewardFunction(model.reward_state, model.architecture, model.norm)(s, a)
        assert (model.architecture["absorbing_reward"] == 0.0) == (q < 0)
    assert rewards[0.0].min() == pytest.approx(0.0, abs=1e-5)
    assert np.mean(rewards[0.5] >= 0) == pytest.approx(0.5, abs=0.01)
    assert np.allclose(rewards[-1.0] - rewards[0.0], rewards[-1.0].min(), atol=1e-5)


def test_algorithm1_refuses_bad_input():
    trajs, _, _ = quadratic_bandit(2, n=64)
    with pytest.raises(ValueError, match="at least 2"):
        fit_reward(trajs[:1], Algorithm1Config())
    with pytest.raises(ValueError, match="kl_target"):
        fit_reward(trajs, Algorithm1Config(kl_target="bogus", policy_steps=1))


def test_a_fit_stops_when_asked_to():
    """A node shutting down cancels its running fit: should_stop is polled in every optimiser loop."""
    trajs, _, _ = quadratic_bandit(2, n=64)
    calls = []

    def stop_after(n):
        def should_stop():
            calls.append(1)
            return len(calls) > n

        return should_stop

    cfg = Algorithm1Config(policy_steps=200, reward_init_steps=200, consistency_steps=200, holdout=0.0)
    # The policy loops check at steps 0, 25, .., 200 (9 times), the consistency loop at 0 .. 175 (8).
    for n in (0, 9, 18):  # stop in the policy fits, the reward initialisation, the consistency fit
        calls.clear()
        with pytest.raises(FitCancelled):
            fit_reward(trajs, cfg, stop_after(n))
        assert len(calls) == n + 1
    calls.clear()
    fit_reward(trajs, cfg, lambda: calls.append(1) or False)
    assert len(calls) == 9 + 9 + 8


def test_a_neural_fit_padded_past_its_memory_limit_is_refused_before_it_pads():
    import tracemalloc

    from lfl_nodes.core.observed import fit_bytes

    trajs = drifting_policies(means=(0.0,) * 10 + (1.0,), n=100)
    long = drifting_policies(means=(1.0,), n=50_000)[0]
    long.policy_index = 10
    cfg = Algorithm1Config(policy_steps=2, reward_init_steps=2, consistency_steps=2, eval_every=1, max_fit_mib=64)
    assert fit_bytes([100] * 11, 2, 1, cfg) < 2**20 < 64 * 2**20 < fit_bytes([100] * 10 + [50_000], 2, 1, cfg)
    tracemalloc.start()
    try:
        for fit in (fit_reward, clone_policy):
            with pytest.raises(ValueError, match=r"11 policies padded to 50000 steps each .* the shortest has 100\) "
                                                 r"needs about \d+ MiB, over max_fit_mib 64"):  # fmt: skip
                fit(trajs[:10] + [long], cfg)
        assert tracemalloc.get_traced_memory()[1] < 2**20  # nothing padded was allocated
    finally:
        tracemalloc.stop()
    assert fit_reward(trajs, cfg).policy_indices == list(range(11))  # the same policies, evened: fitted
    with pytest.raises(ValueError, match="max_fit_mib"):
        Algorithm1Config(max_fit_mib=0)


def drifting_policies(means=(0.0, 0.5, 1.0), std=0.5, n=1024):
    """Consecutive state-independent Gaussian policies whose mean drifts: KL(pi_k || pi_k+1) = 0.5."""
    rng = np.random.default_rng(4)
    stats = dict(obs_mean=np.zeros(2), obs_var=np.ones(2), obs_count=1.0)
    out = []
    for k, mu in enumerate(means):
        s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        a = rng.normal(mu, std, (n, 1)).astype(np.float32)
        out.append(Trajectory(s, s, a, np.zeros(n, bool), np.zeros(n, bool), policy_index=k, **stats))
    return out


def test_clone_pool_init_follows_the_last_policy_and_kl_targets_are_reported():
    trajs = drifting_policies()
    kw = dict(policy_steps=600, reward_init_steps=600, consistency_steps=1, seed=0)
    clones = {}
    for name, extra in {
        "pooled": dict(clone_window=0),
        "pool_init": dict(clone_window=1, clone_pool_init=True),
    }.items():
        model = fit_reward(trajs, Algorithm1Config(**kw, **extra))
        actor = GaussianActor(2, 1)
        actor.load_state_dict(model.cloned_policy)
        with torch.no_grad():
            clones[name] = (
                actor.mean(torch.as_tensor(trajs[-1].observations)).mean().item(),
                actor.log_std.exp().item(),
            )
        assert len(model.kl_per_update) == 2 and all(0.3 < kl < 0.8 for kl in model.kl_per_update), model.kl_per_update
    assert abs(clones["pooled"][0] - 0.5) < 0.15 and clones["pooled"][1] > 0.58, clones  # the window's average
    assert abs(clones["pool_init"][0] - 1.0) < 0.15 and abs(clones["pool_init"][1] - 0.5) < 0.06, clones


def test_drift_model_resolves_steps_that_independent_fits_cannot():
    """11 policies whose mean moves 0.08 and whose std shrinks 3 % per step (true KL about 0.005 per
    step): one fit per D_k sees mostly noise, the drift model pi(a | s, t_k) fitted on all of them sees
    the steps, and its last policy (the clone) is policy K rather than the window's average."""
    rng = np.random.default_rng(4)
    stats = dict(obs_mean=np.zeros(2), obs_var=np.ones(2), obs_count=1.0)
    mus, stds = 0.08 * np.arange(11), 0.8 * np.exp(-0.03 * np.arange(11))
    trajs = []
    for k, (mu, sd) in enumerate(zip(mus, stds, strict=True)):
        obs = rng.uniform(-1, 1, (512, 2)).astype(np.float32)
        act = rng.normal(mu, sd, (512, 1)).astype(np.float32)
        trajs.append(Trajectory(obs, obs, act, np.zeros(512, bool), np.zeros(512, bool), policy_index=k, **stats))
    true_kl = np.log(stds[1:] / stds[:-1]) + (stds[:-1] ** 2 + np.diff(mus) ** 2) / (2 * stds[1:] ** 2) - 0.5
    kw = dict(policy_steps=600, reward_init_steps=600, consistency_steps=1, seed=0)
    fits = {m: fit_reward(trajs, Algorithm1Config(policy_model=m, **kw)) for m in ("independent", "drift")}
    assert np.mean(fits["independent"].kl_per_update) > 3 * true_kl.mean(), fits["independent"].kl_per_update
    drift = np.array(fits["drift"].kl_per_update)
    assert np.all(drift < 3 * true_kl) and abs(drift.mean() - true_kl.mean()) < 0.5 * true_kl.mean(), (drift, true_kl)
    actor = GaussianActor(2, 1)
    actor.load_state_dict(fits["drift"].cloned_policy)
    with torch.no_grad():
        mu = actor.mean(torch.as_tensor(trajs[-1].observations)).mean().item()
    assert abs(mu - mus[-1]) < 0.08 and abs(actor.log_std.exp().item() - stds[-1]) < 0.05, (mu, actor.log_std.exp())
    assert fits["drift"].architecture["policy_model"] == "drift"
    assert fits["drift"].seconds["reward_init"] < fits["independent"].seconds["reward_init"]  # no separate fit
    with pytest.raises(ValueError, match="clone_pool_init"):
        Algorithm1Config(policy_model="drift", clone_pool_init=True)


def constant_actor(mu: float, std: float, obs_dim: int = 2, hidden: int = 16) -> dict[str, torch.Tensor]:
    """A GaussianActor state dict of N(mu, std^2) in every state."""
    actor = GaussianActor(obs_dim, 1, hidden)
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        actor.mean[4].bias.fill_(mu)
        actor.log_std.fill_(np.log(std))
    return {k: v.clone() for k, v in actor.state_dict().items()}


def test_algorithm1_on_given_policies_uses_them_as_step_1_and_the_clone():
    """The oracle: the learner's real policies in place of step 1's fits (means 0, 0.5, 1, std 0.5:
    KL(pi_k || pi_k+1) = 0.5 exactly), the last of them as pi_phi, whatever their hidden size."""
    trajs = drifting_policies()
    given = {k: constant_actor(mu, 0.5) for k, mu in enumerate((0.0, 0.5, 1.0))}
    model = fit_reward(trajs, Algorithm1Config(consistency_steps=50, seed=0), policies=given)
    assert all(torch.equal(model.cloned_policy[k], given[2][k]) for k in given[2])
    assert model.kl_per_update == pytest.approx([0.5, 0.5], abs=1e-5)
    assert model.architecture["policy_model"] == "given" and model.architecture["hidden"] == 16
    r = RewardFunction(model.reward_state, model.architecture, model.norm)
    out = r(trajs[0].observations[:5], trajs[0].actions[:5])
    assert out.shape == (5,) and np.all(np.isfinite(out))
    with pytest.raises(ValueError, match=r"no policy for trajectories \[1\]"):
        fit_reward(trajs, Algorithm1Config(), policies={0: given[0], 2: given[2]})
    with pytest.raises(ValueError, match="policy 2 is not a GaussianActor state dict of the shape of policy 0"):
        fit_reward(trajs, Algorithm1Config(), policies={**given, 2: constant_actor(1.0, 0.5, hidden=8)})
    with pytest.raises(ValueError, match="obs_dim 3"):
        fit_reward(trajs, Algorithm1Config(), policies={k: constant_actor(0.0, 0.5, obs_dim=3) for k in given})


def test_drift_members_are_the_drift_model_at_their_times():
    torch.manual_seed(0)
    model = DriftGaussian(5, 2, 16)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    times = [-0.5, 0.1, 0.5]
    members = model.members(times)
    obs, act = torch.randn(3, 7, 5), torch.randn(3, 7, 2)
    x = torch.cat([obs, torch.tensor(times).view(3, 1, 1).expand(3, 7, 1)], -1)
    direct = torch.stack([model.log_prob(x[i : i + 1], act[i : i + 1])[0] for i in range(3)])
    torch.testing.assert_close(members.log_prob(obs, act), direct)
    with pytest.raises(ValueError, match="policy_model"):
        fit_reward(drifting_policies(), Algorithm1Config(policy_model="linear"))


def test_table3_harness_runs_every_arm_from_one_clone_and_scores_both_modes(tmp_path):
    import csv

    cfg = ExperimentConfig(
        learner=PPOConfig(env_id="Pendulum-v1", num_envs=2, num_steps=128, num_minibatches=2, update_epochs=2, seed=0),
        observed=[1, 2, 3], learner_run_updates=8, observer_updates=1, eval_episodes=1,
        algorithm1=Algorithm1Config(policy_steps=10, reward_init_steps=10, consistency_steps=10),
        trex=TrexConfig(pairs=40, steps=5, ensemble=2), corr_segments=20, corr_episodes=1, corr_heldout=1)  # fmt: skip
    r = run_experiment(cfg, progress=lambda m: None)
    s, n = r["scores"], r["normalized"]
    assert set(s) == {"learner_first", *ARMS} and set(n) == set(ARMS)
    for arm in ARMS:
        for m in MODES:  # each arm against the learner in the same mode
            first, last = s["learner_first"][m], s["learner_last"][m]
            assert n[arm][m] == pytest.approx((s[arm][m] - first) / (last - first))
    assert n["learner_last"] == {"sampled": 1.0, "mean_action": 1.0}
    assert s["bc"]["mean_action"] != s["bc"]["sampled"]
    for arm in PPO_ARMS:
        (point,) = r["curves"][arm]  # the last update is always on the curve
        assert point["update"] == 1 and point["return"] == s[arm]["sampled"]
        assert point["mean_action_return"] == s[arm]["mean_action"] and np.isfinite(point["ln_std"])
    # Same clone, same PPO settings and seed: the arms differ by their reward alone, so the std each
    # reaches differs, while the true reward's arm matches no learned one.
    assert len({r["curves"][a][0]["ln_std"] for a in PPO_ARMS}) == len(PPO_ARMS)
    for name in ("lfl", "trex_time"):
        assert set(r["reward_corr"][name]) == {"all", "learner", "all_per_step", "own", "own_per_step"}
        assert all(-1 <= v <= 1 for v in r["reward_corr"][name].values())
    assert 0 <= r["trex"]["losses"]["held_out_accuracy"] <= 1
    assert r["heldout_policies"] == [0]
    assert len(r["kl_true"]) == len(r["kl_fitted"]) == 2 and all(kl > 0 for kl in r["kl_true"] + r["kl_fitted"])
    assert {"learner", "evaluation", "algorithm1", "trex", "correlation", *PPO_ARMS} == set(r["phase_seconds"])
    # Observer-only PPO settings leave the learner (and so the observed data) alone; a subset of arms
    # runs only those.
    lines = []
    frozen = run_experiment(replace(cfg, observer_ppo={"learn_std": False}, arms=("lfl", "zero_reward"),
                                    observer_updates=2), progress=lines.append, metrics_dir=tmp_path)  # fmt: skip
    # Progress: every update with its rate and the seconds left, each Algorithm 1 phase as it ends.
    assert re.fullmatch(r"learner update 1/4: train return \S+, \d+ steps/s, ETA \d+ s", lines[0]), lines[0]
    assert any(re.fullmatch(r"zero_reward update 2/2: \d+ steps/s, ETA 0 s", x) for x in lines), lines
    assert any(x.startswith("Algorithm 1: consistency done in ") for x in lines)
    for arm in ("learner_first", "learner_last", "bc"):
        assert frozen["scores"][arm] == s[arm]
    assert set(frozen["curves"]) == {"lfl", "zero_reward"} and "trex_time" not in frozen["reward_corr"]
    assert frozen["curves"]["lfl"][-1]["ln_std"] != r["curves"]["lfl"][-1]["ln_std"]
    assert frozen["observer_ppo"]["learn_std"] is False and frozen["learner_ppo"]["learn_std"] is True
    # The run's metrics: a row per PPO update of the learner and of each arm run, a row per fit.
    read = lambda name: list(csv.DictReader((tmp_path / f"{name}.csv").open()))  # noqa: E731
    assert sorted(p.name for p in tmp_path.glob("*.csv")) == ["algorithm1.csv", "learner.csv", "lfl.csv",
                                                              "zero_reward.csv"]  # fmt: skip
    ppo_columns = {"update", "env_steps", "steps_per_second", "loss_policy_loss", "loss_value_loss",
                   "loss_approx_kl", "loss_clip_fraction", "loss_entropy", "seconds_env", "seconds_update"}  # fmt: skip
    learner = read("learner")
    assert [r["update"] for r in learner] == ["1", "2", "3", "4"] and ppo_columns | {"train_return"} <= set(learner[0])
    for arm in ("lfl", "zero_reward"):
        rows = read(arm)
        assert [r["update"] for r in rows] == ["1", "2"] and ppo_columns <= set(rows[0])
        assert rows[0]["return_mean"] == "nan"  # scored at the last update only (and every 10th)
        curve = frozen["curves"][arm][-1]
        assert float(rows[1]["return_mean"]) == pytest.approx(curve["return"], rel=1e-5)
        assert float(rows[1]["mean_action_return"]) == pytest.approx(curve["mean_action_return"], rel=1e-5)
        assert all(float(r["loss_entropy"]) == float(r["loss_entropy"]) for r in rows)  # finite, not empty
    (fit,) = read("algorithm1")
    assert fit["policies"] == "1..3" and fit["num_policies"] == "3" and float(fit["seconds"]) > 0
    phases = ("policies", "divergences", "reward_init", "consistency")
    columns = {"loss_consistency", "loss_policies_holdout_nll", "loss_clone_holdout_nll", "kl_mean"}
    assert columns | {f"phase_seconds_{p}" for p in phases} <= set(fit)
    # The oracle: Algorithm 1 on the real policies measures the learner's own KL (the harness
    # computes it apart, with torch.distributions), is scored like the observer and runs after it.
    o = run_experiment(replace(cfg, oracle=True, arms=("lfl",)), progress=lambda m: None)
    assert o["curves"]["lfl"] == r["curves"]["lfl"] and o["kl_fitted"] == r["kl_fitted"]
    assert o["oracle"]["kl"] == pytest.approx(o["kl_true"], rel=1e-2, abs=1e-7)  # float32 at KL ~ 1e-5
    first, last = s["learner_first"]["sampled"], s["learner_last"]["sampled"]
    assert o["oracle"]["normalized"]["sampled"] == pytest.approx(
        (o["oracle"]["scores"]["sampled"] - first) / (last - first)
    )
    assert 0 < o["oracle"]["alg1_seconds"] < o["phase_seconds"]["oracle"]
    assert (r["learner_ppo"]["num_updates"], r["learner_ppo"]["anneal_updates"]) == (4, 8)
    with pytest.raises(ValueError, match="learner_run_updates"):
        run_experiment(replace(cfg, learner_run_updates=3), progress=lambda m: None)  # observed up to 3: needs 4
    with pytest.raises(ValueError, match="clip_obs"):
        run_experiment(replace(cfg, oracle=True, algorithm1=replace(cfg.algorithm1, clip_obs=5.0)),
                       progress=lambda m: None)  # fmt: skip
    with pytest.raises(ValueError, match="unknown arms"):
        replace(cfg, arms=("lfl", "gail"))


def test_a_fit_started_from_a_prior_is_that_prior_before_any_step():
    rng = np.random.default_rng(1)
    obs, act = torch.as_tensor(rng.standard_normal((1, 256, 3)), dtype=torch.float32), torch.randn(1, 256, 2)
    prior = fit_policies(obs, act, torch.ones(1, 256), Algorithm1Config(policy_steps=50))
    start = fit_policies(obs.expand(3, -1, -1), act.expand(3, -1, -1), torch.ones(3, 256),
                         Algorithm1Config(policy_steps=0), init=prior)  # fmt: skip
    for k in range(3):
        assert all(torch.equal(v, prior.member_state(0)[n]) for n, v in start.member_state(k).items())


def test_clone_pool_init_stops_its_fine_tune_on_pairs_the_prior_never_fitted(monkeypatch):
    import lfl_nodes.core.algorithm1 as alg1

    calls = []
    real = alg1.fit_policies

    def spy(obs, act, mask, cfg, should_stop=None, init=None, held=None, **kw):
        calls.append((obs.shape, held))
        return real(obs, act, mask, cfg, should_stop, init, held, **kw)

    monkeypatch.setattr(alg1, "fit_policies", spy)
    trajs = drifting_policies(n=200)
    fit_reward(trajs, Algorithm1Config(policy_steps=5, reward_init_steps=5, consistency_steps=1, clone_window=2,
                                       clone_pool_init=True))  # fmt: skip
    (_, _), (pooled_shape, held_prior), (ft_shape, held_ft) = calls  # step 1, the prior, the fine-tune
    assert pooled_shape[1] == 600 and ft_shape[1] == 400 and held_prior.sum() > 0
    assert torch.equal(held_ft, held_prior[:, 200:])  # the last two trajectories' rows of the prior's draw


def test_snapshot_kl_is_kl_of_the_first_from_the_second_each_on_its_own_normalisation():
    from lfl_nodes.bench.experiment import snapshot_kl
    from lfl_nodes.core.ppo import PolicySnapshot

    def snap(bias, log_std, mean, var):
        a = GaussianActor(2, 1)
        with torch.no_grad():
            a.mean[4].weight.zero_()
            a.mean[4].bias.fill_(bias)
            a.log_std.fill_(log_std)
        return PolicySnapshot(a.state_dict(), np.array(mean, float), np.array(var, float), 1.0)

    obs = np.random.default_rng(0).standard_normal((50, 2))
    p, q = snap(0.0, 0.0, [0, 0], [1, 1]), snap(1.0, np.log(2.0), [5, 5], [4, 4])
    closed = np.log(2.0) + (1.0 + 1.0) / (2 * 4.0) - 0.5  # KL(N(0, 1) || N(1, 2^2)); means ignore s
    assert snapshot_kl(p, q, obs, 64, 10.0) == pytest.approx(closed, rel=1e-5)
    assert snapshot_kl(q, p, obs, 64, 10.0) != pytest.approx(closed, rel=1e-3)
    assert snapshot_kl(p, p, obs, 64, 10.0) == 0.0
    # Each policy's own normalisation: the same state-dependent mean sees obs through each snapshot's stats.
    torch.manual_seed(0)
    r = snap(0.0, 0.0, [0, 0], [1, 1])
    r.actor["mean.4.weight"][:] = 1.0
    moved = PolicySnapshot(r.actor, np.array([100.0, 100.0]), np.ones(2), 1.0)  # every state clipped to -10
    a = GaussianActor(2, 1)
    a.load_state_dict(r.actor)
    with torch.no_grad():
        gap = a.mean(torch.as_tensor(obs, dtype=torch.float32)) - a.mean(torch.full((50, 2), -10.0))
    assert snapshot_kl(r, moved, obs, 64, 10.0) == pytest.approx(float((gap**2 / 2).mean()), rel=1e-4)
    assert float((gap**2).mean()) > 0.1


def _reward_corr(model, m, c):
    r = RewardFunction(model.reward_state, model.architecture, model.norm)
    grid = np.linspace(-1.5, 1.5, 61).astype(np.float32)
    corrs = []
    for si in np.repeat(np.linspace(-1.2, 1.2, 9)[:, None], 2, axis=1).astype(np.float32):
        true = -c / 2 * (grid - m(si[None])[0, 0]) ** 2
        corrs.append(np.corrcoef(r(np.repeat(si[None], 61, 0), grid[:, None]), true)[0, 1])
    return float(np.median(corrs))


@pytest.mark.slow
def test_minibatches_are_the_full_batch_when_they_cover_the_data_and_still_recover_the_reward():
    trajs, m, c = quadratic_bandit(0)
    short = Algorithm1Config(gamma=0.0, policy_steps=100, reward_init_steps=100, consistency_steps=50, seed=0)
    full = fit_reward(trajs, short)
    covered = fit_reward(trajs, replace(short, batch_pairs=4096))  # 2048 pairs per policy: the full batch
    assert all(torch.equal(full.reward_state[k], covered.reward_state[k]) for k in full.reward_state)
    mini = fit_reward(trajs, replace(short, batch_pairs=256))
    assert not all(torch.equal(full.reward_state[k], mini.reward_state[k]) for k in full.reward_state)
    cfg = replace(short, policy_steps=1500, reward_init_steps=1500, consistency_steps=500, batch_pairs=256)
    assert _reward_corr(fit_reward(trajs, cfg), m, c) > 0.98
    with pytest.raises(ValueError, match="batch_pairs"):
        Algorithm1Config(batch_pairs=-1)


def test_algorithm1_device_is_validated_and_a_cuda_fit_matches_the_cpu_one():
    with pytest.raises(ValueError, match="device must be auto, cpu or cuda"):
        Algorithm1Config(device="tpu")
    trajs, m, c = quadratic_bandit(0)
    cfg = Algorithm1Config(gamma=0.0, policy_steps=200, reward_init_steps=200, consistency_steps=100, seed=0)
    cpu = fit_reward(trajs, cfg)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            Algorithm1Config(device="cuda")
        auto = fit_reward(trajs, replace(cfg, device="auto"))  # auto is the cpu here: the same bits
        assert all(torch.equal(cpu.reward_state[k], auto.reward_state[k]) for k in cpu.reward_state)
        return
    gpu = fit_reward(trajs, replace(cfg, device="cuda"))  # same draws, other kernels: close, not equal
    assert all(v.device.type == "cpu" for v in gpu.reward_state.values())
    s = np.random.default_rng(0).uniform(-1, 1, (500, 2)).astype(np.float32)
    a = np.random.default_rng(1).uniform(-1.5, 1.5, (500, 1)).astype(np.float32)
    r_cpu, r_gpu = (RewardFunction(x.reward_state, x.architecture, x.norm)(s, a) for x in (cpu, gpu))
    assert np.corrcoef(r_cpu, r_gpu)[0, 1] > 0.999 and _reward_corr(gpu, m, c) > 0.95


def test_the_recovered_reward_as_a_gymnasium_wrapper(tmp_path):
    import gymnasium as gym

    from lfl_nodes.core.checkpoint import CheckpointError, save_checkpoint
    from lfl_nodes.core.recovered_reward import RecoveredReward
    from lfl_nodes.core.reward_fitting import fit_reward_model

    cfg = PPOConfig(env_id="InvertedPendulum-v5", num_updates=3, seed=0, **SMALL)
    trajs = [u.trajectory for u in train(cfg)]
    tiny = Algorithm1Config(policy_steps=20, reward_init_steps=20, consistency_steps=20)
    header, weights, policy = fit_reward_model(trajs, "run", cfg.env_id, neural=tiny)
    header.version = 1
    path = save_checkpoint(tmp_path, header, weights, policy)
    env = RecoveredReward(gym.make(cfg.env_id), path)
    obs, _ = env.reset(seed=0)
    state = {k: torch.as_tensor(v) for k, v in decode_tensors(weights, header.sha256, "w").items()}
    model = RewardFunction(state, header.architecture, header.norm)
    for _ in range(5):
        a = env.action_space.sample()
        nxt, r, term, trunc, info = env.step(a)
        want = model(np.asarray(obs, np.float32)[None], np.asarray(a, np.float32)[None])[0]
        assert r == pytest.approx(float(want)) and info["true_reward"] in (0.0, 1.0)  # the env's own reward
        obs = nxt
    with pytest.raises(CheckpointError, match=r"\(obs, act\)"):
        RecoveredReward(gym.make("HalfCheetah-v5"), path)
    (tmp_path / "reward_v0001.safetensors").write_bytes(b"x" + weights[1:])
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        RecoveredReward(gym.make(cfg.env_id), path)


def test_a_fit_reports_each_phase_and_its_progress_while_it_runs(monkeypatch):
    import lfl_nodes.core.algorithm1 as a1

    monkeypatch.setattr(a1, "PROGRESS_S", 0.0)  # report at every poll (every 25 steps)
    trajs, _, _ = quadratic_bandit(0)
    calls = []
    cfg = Algorithm1Config(gamma=0.0, policy_steps=100, reward_init_steps=100, consistency_steps=100, patience=0)
    quiet = fit_reward(trajs, cfg)
    model = fit_reward(trajs, cfg, progress=lambda phase, s, done, at: calls.append((phase, done, at)))
    assert [p for p, done, _ in calls if done] == ["policies", "divergences", "reward_init", "consistency"]
    assert all(at is None for _, done, at in calls if done)
    running = [p for p, done, _ in calls if not done]
    assert running.count("consistency") == 4 and running.count("policies") >= 4 and "reward_init" in running
    # A running phase says where its fit is: step of steps and, from the second report, an ETA
    # (not a bound here: patience 0 never stops a fit early).
    at = [a for p, done, a in calls if p == "consistency" and not done]
    assert [(a.step, a.steps) for a in at] == [(0, 100), (25, 100), (50, 100), (75, 100)]
    assert math.isnan(at[0].eta_s) and all(a.eta_s >= 0 and not a.bound for a in at[1:])
    assert str(at[0]) == "step 0/100" and re.fullmatch(r"step 25/100, loss [-\d.e+]+, ETA \d+ s", str(at[1]))
    # The loss a report carries is its fit's last step's: at step 25, the loss a 25-step fit ends on.
    ended = fit_reward(trajs, replace(cfg, consistency_steps=25)).losses["consistency"]
    assert math.isnan(at[0].loss) and at[1].loss == pytest.approx(ended, rel=1e-6)
    bounded = Algorithm1Config(gamma=0.0, policy_steps=100, reward_init_steps=100, consistency_steps=100)
    calls.clear()
    fit_reward(trajs, bounded, progress=lambda phase, s, done, at: calls.append((phase, done, at)))
    at = [a for p, done, a in calls if p == "policies" and not done and a is not None and a.step > 0]
    assert at and all(a.bound and re.match(rf"step {a.step}/100, loss \S+, ETA <= ", str(a)) for a in at)
    assert all(torch.equal(quiet.reward_state[k], model.reward_state[k]) for k in quiet.reward_state)  # same fit


def test_observer_train_makes_a_policy_from_a_checkpoint_with_no_dds(tmp_path, capsys):
    import csv
    import json

    from safetensors.numpy import load_file

    from lfl_nodes.core.checkpoint import save_checkpoint, sha256
    from lfl_nodes.core.provenance import git_commit
    from lfl_nodes.core.reward_fitting import fit_reward_model
    from lfl_nodes.nodes.observer_train import main

    cfg = PPOConfig(env_id="InvertedPendulum-v5", num_updates=3, seed=0, **SMALL)
    trajs = [u.trajectory for u in train(cfg)]
    tiny = Algorithm1Config(policy_steps=20, reward_init_steps=20, consistency_steps=20)
    header, weights, policy = fit_reward_model(trajs, "run", cfg.env_id, neural=tiny)
    assert header.commit == git_commit() and header.commit not in ("", "unknown")  # the code that fitted it
    header.version = 1
    ckpt = save_checkpoint(tmp_path / "ckpt", header, weights, policy)
    sets = ["num_updates=2", "num_envs=2", "num_steps=128", "num_minibatches=2", "eval_every=1", "eval_episodes=2"]
    main([str(ckpt), "--out", str(tmp_path / "p"), *[x for s in sets for x in ("--set", s)]])
    rows = list(csv.DictReader((tmp_path / "p" / "curve.csv").open()))
    assert [r["update"] for r in rows] == ["0", "1", "2"] and all(float(r["mean_action_return"]) > 0 for r in rows)
    meta = json.loads((tmp_path / "p" / "policy.json").read_text())
    assert meta["sha256"] == sha256((tmp_path / "p" / meta["weights"]).read_bytes())
    assert meta["commit"] == git_commit() and meta["reward_commit"] == header.commit
    updates = list(csv.DictReader((tmp_path / "p" / "metrics.csv").open()))  # a row per PPO update
    assert [r["update"] for r in updates] == ["1", "2"]
    assert {"loss_approx_kl", "loss_entropy", "loss_policy_loss", "steps_per_second", "return_mean"} <= set(updates[0])
    actor = GaussianActor(4, 1, 64)
    actor.load_state_dict({k: torch.as_tensor(v) for k, v in load_file(tmp_path / "p" / meta["weights"]).items()})
    assert meta["env_id"] == "InvertedPendulum-v5" and (tmp_path / "p" / "curve.png").stat().st_size > 1000
    with pytest.raises(SystemExit) as e:  # an existing output is never overwritten
        main([str(ckpt), "--out", str(tmp_path / "p")])
    assert e.value.code == 1 and "exists" in capsys.readouterr().err
    (tmp_path / "ckpt" / "reward_v0001.safetensors").write_bytes(b"x" + weights[1:])
    with pytest.raises(SystemExit) as e:
        main([str(ckpt), "--out", str(tmp_path / "q")])
    assert e.value.code == 1 and "sha256 mismatch" in capsys.readouterr().err and not (tmp_path / "q").exists()
    (tmp_path / "ckpt" / "reward_v0001.safetensors").write_bytes(weights)
    for sets, problem in ((["env_id=Hopper-v5"], r"a reward for \(obs, act\) = \(4, 1\), Hopper-v5 has \(11, 3\)"),
                          (["hidden=128"], "does not load for InvertedPendulum-v5 with hidden 128")):  # fmt: skip
        with pytest.raises(SystemExit) as e:  # refused naming the file, before any output is made
            main([str(ckpt), "--out", str(tmp_path / "q"), *[x for s in sets for x in ("--set", s)]])
        err = capsys.readouterr().err
        assert e.value.code == 1 and re.search(problem, err) and str(ckpt) in err, err
        assert not (tmp_path / "q").exists()


def test_a_learner_without_normalisation_is_standardised_by_its_data_not_clipped_raw():
    rng = np.random.default_rng(0)
    trajs = []
    for k in range(3):  # raw observations far beyond clip_obs (10), actions that follow them
        s = rng.normal([30.0, 0.0], [20.0, 1.0], (512, 2)).astype(np.float32)
        a = (0.02 * s[:, :1] + 0.1 * k + rng.normal(0, 0.1, (512, 1))).astype(np.float32)
        trajs.append(Trajectory(s, s, a, np.zeros(512, bool), np.zeros(512, bool), policy_index=k))
    model = fit_reward(trajs, Algorithm1Config(policy_steps=200, reward_init_steps=200, consistency_steps=20))
    pooled = np.concatenate([t.observations for t in trajs]).astype(np.float64)
    np.testing.assert_allclose(model.obs_mean, pooled.mean(0), rtol=1e-6)
    np.testing.assert_allclose(model.obs_var, pooled.var(0), rtol=1e-6)
    # The clone follows the observations where raw clipping at 10 would have made them one state.
    actor = GaussianActor(2, 1)
    actor.load_state_dict(model.cloned_policy)
    s = (np.array([[30.0, 0.0], [60.0, 0.0]]) - model.obs_mean) / np.sqrt(model.obs_var)
    with torch.no_grad():
        mu = actor.mean(torch.as_tensor(s, dtype=torch.float32))[:, 0].numpy()
    assert mu[1] - mu[0] > 0.3  # the data's slope: 0.02 * 30 = 0.6


def heteroscedastic_policies(n=1024, K=3):
    """Consecutive policies whose std depends on the state (0.1 at s_0 = -1 up to 0.9 at s_0 = 1)
    and whose mean drifts: a fixed-std policy class cannot say where the learner is sure."""
    rng = np.random.default_rng(5)
    stats = dict(obs_mean=np.zeros(2), obs_var=np.ones(2), obs_count=1.0)
    out = []
    for k in range(K):
        s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        a = rng.normal(0.3 * k, 0.5 + 0.4 * s[:, :1]).astype(np.float32)
        out.append(Trajectory(s, s, a, np.zeros(n, bool), np.zeros(n, bool), policy_index=k, **stats))
    return out


@pytest.mark.parametrize("policy_model", ["independent", "drift"])
def test_a_state_dependent_std_in_step_1_changes_the_targets_alone(policy_model):
    """policy_std=state: step 1's policies learn where the learner is sure (a better held-out
    likelihood and std(s) that follows the data's), the targets change, and pi_phi is the fixed-std
    fit's to the last bit (the clone and the rest of the fit's draws are the baseline's)."""
    trajs = heteroscedastic_policies()
    kw = dict(policy_model=policy_model, policy_steps=400, reward_init_steps=200, consistency_steps=20, seed=0)
    fixed, state = (fit_reward(trajs, Algorithm1Config(**kw, policy_std=s)) for s in ("fixed", "state"))
    assert all(torch.equal(fixed.cloned_policy[k], state.cloned_policy[k]) for k in fixed.cloned_policy)
    assert state.losses["policies_state_std_holdout_nll"] < fixed.losses["policies_holdout_nll"] - 0.1, state.losses
    assert not np.allclose(fixed.kl_per_update, state.kl_per_update)
    assert any(not torch.equal(fixed.reward_state[k], state.reward_state[k]) for k in fixed.reward_state)
    # The fitted std(s) itself: fit_policies with a state-std model on the last trajectory.
    from lfl_nodes.core.policy_fits import BatchedGaussian

    t = trajs[-1]
    o, a = torch.as_tensor(t.observations)[None], torch.as_tensor(t.actions)[None]
    pol = fit_policies(o, a, torch.ones(1, o.shape[1]), Algorithm1Config(policy_steps=400),
                       model=BatchedGaussian(1, 2, 1, 64, state_std=True))  # fmt: skip
    with torch.no_grad():
        _, std = pol.mean_std(torch.tensor([[[-0.8, 0.0], [0.0, 0.0], [0.8, 0.0]]]))
    assert std[0, :, 0].tolist() == pytest.approx([0.18, 0.5, 0.82], rel=0.15), std  # 1024 pairs
    with pytest.raises(ValueError, match="state-dependent std"):
        pol.member_state(0)
    with pytest.raises(ValueError, match="policy_std"):
        Algorithm1Config(policy_std="learned")


def test_a_trust_region_learner_model_puts_the_rewards_peak_ahead_of_the_learner():
    """beta_m: the learner's step modelled as soft-greedy with a KL penalty beta_m to its last policy.
    The targets are (alpha_m + beta_m)[ln pi_{k+1} + gamma rho_k] - beta_m ln pi_k exactly, and on the
    learner's own policies (means 0, 0.5, 1; std 0.5) the paper's reward (beta_m = 0) peaks at the
    last policy's mean, and beta_m = alpha_m moves its peak ahead along the learner's drift, by
    about the beta_m / alpha_m = 1 update (0.5) that inverting one improvement alone gives."""
    from lfl_nodes.core.improvements import improvement_targets
    from lfl_nodes.core.observed import observe
    from lfl_nodes.core.policy_fits import BatchedGaussian, member_slice_log_prob

    trajs = drifting_policies(n=256)
    given = {k: constant_actor(mu, 0.5) for k, mu in enumerate((0.0, 0.5, 1.0))}
    paper, tr = Algorithm1Config(), Algorithm1Config(beta_m=0.7)
    obs = observe(trajs, paper, torch.device("cpu"), given=True)
    pols = BatchedGaussian.from_actors([given[k] for k in range(3)])
    t0, _ = improvement_targets(obs, pols, paper)
    t1, _ = improvement_targets(obs, pols, tr)
    lp_own = member_slice_log_prob(pols, obs.own_obs[:2], obs.acts[:2], offset=0)
    torch.testing.assert_close(t1, (1.4 / 0.7) * t0 - 0.7 * lp_own)
    means = {}
    for name, cfg in (("paper", paper), ("trust_region", tr)):
        model = fit_reward(trajs, replace(cfg, consistency_steps=3000, learning_rate=3e-3, seed=0), policies=given)
        r = RewardFunction(model.reward_state, model.architecture, model.norm)
        a = np.linspace(-1, 3, 401, dtype=np.float32)[:, None]
        s = np.repeat(trajs[0].observations[:1], len(a), 0)
        means[name] = float(a[np.argmax(r(s, a)), 0])  # the reward's best action in a state
    assert abs(means["paper"] - 1.0) < 0.1 and 0.4 < means["trust_region"] - means["paper"] < 1.0, means
    with pytest.raises(ValueError, match="beta_m"):
        Algorithm1Config(beta_m=-1.0)


def linear_quadratic_improvement(seed, n=4096, q=1.0, gamma=0.9, alpha=0.3, k1=-0.5, std1=0.5):
    """s' = s + a, r(s) = -q s^2 (state only), pi_1 = N(k1 s, std1^2). Its soft value is -P s^2 + c
    with P = q / (1 - gamma (1 + k1)^2), so SPI(pi_1) is exactly N(-s, alpha / (2 gamma P))."""
    rng = np.random.default_rng(seed)
    P = q / (1 - gamma * (1 + k1) ** 2)
    z = np.zeros(n, bool)
    stats = dict(obs_mean=np.zeros(1), obs_var=np.ones(1), obs_count=1.0)
    trajs = []
    for k, (gain, std) in enumerate([(k1, std1), (-1.0, math.sqrt(alpha / (2 * gamma * P)))]):
        s = rng.uniform(-1.5, 1.5, (n, 1)).astype(np.float32)
        a = (gain * s + rng.normal(0, std, (n, 1))).astype(np.float32)
        trajs.append(Trajectory(s, s + a, a, z, z, policy_index=k, **stats))
    return trajs


def test_state_only_recovery_finds_a_state_reward_that_ignores_the_action():
    """Sec. 4.3: under deterministic dynamics the state-only R(s) of the consistency fit is the true
    reward up to a constant (and alpha_m / alpha); the clone is the one the paper's reward starts from."""
    trajs = linear_quadratic_improvement(0, n=2048)
    cfg = Algorithm1Config(reward_input="state", policy_model="drift", gamma=0.9, policy_steps=500,
                           consistency_steps=1000, seed=0)  # fmt: skip
    model = fit_reward(trajs, cfg)
    assert model.architecture["kind"] == "state_mlp"
    r = RewardFunction(model.reward_state, model.architecture, model.norm)
    s = np.linspace(-1.2, 1.2, 25, dtype=np.float32)[:, None]
    a = np.random.default_rng(1).normal(size=(25, 1)).astype(np.float32)
    assert np.array_equal(r(s, a), r(s, -a))
    assert np.corrcoef(r(s, a), -(s[:, 0] ** 2))[0, 1] > 0.98
    clone, _ = clone_policy(trajs, cfg)
    assert all(torch.equal(v, clone[k]) for k, v in model.cloned_policy.items())
    with pytest.raises(ValueError, match="reward_input"):
        Algorithm1Config(reward_input="states")
    with pytest.raises(ValueError, match="state_head and residual"):
        Algorithm1Config(reward_input="state", state_head=16)
