"""T-REX with preferences from time order (Brown, Goo, Nagarajan, Niekum, ICML 2019): the rival
reward learner that uses the same input as Algorithm 1, the observed policies' state-action stream.

Of two snippets from observed policies k < l, the one from l is preferred, and it starts no
earlier in its episode than the other (their learner-progress variant: a later snippet of a better
policy, so that "later in the episode" is not what separates the pair). The reward is state-only,
an ensemble of nets each fitted on its own pairs with the Bradley-Terry loss on the snippets'
summed rewards; the reward is the ensemble's mean (their released ensemble wrapper used only the
last member). Neither their hand-made control cost nor their x-position evaluation is used.

The result is a ``RewardModelResult`` (kind ``trex_state``), so the observer node, its checkpoints
and the observer's PPO take it as they take Algorithm 1's. Its cloned policy is Algorithm 1's clone
of the last policy (``algorithm1.clone_policy``), so both reward learners start the observer from
the same place.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from lfl_nodes.core.algorithm1 import Algorithm1Config, StopCheck, clone_policy
from lfl_nodes.core.allocator import retain_freed_memory
from lfl_nodes.core.config_help import check_range
from lfl_nodes.core.metrics import eta_s
from lfl_nodes.core.normalization import RunningMeanStd
from lfl_nodes.core.policy_fits import FitStep, Progress, check_stop
from lfl_nodes.core.preferences import preference_pairs
from lfl_nodes.core.reward_model import MAX_ENSEMBLE, MAX_WIDTH, RewardModelResult, TrexNet
from lfl_nodes.core.trajectory import Trajectory


@dataclass
class TrexConfig:
    """T-REX (time-order preferences) settings; defaults follow the authors' MuJoCo setup where it
    fits this data (an ensemble of 5 state-only nets, snippets of about 50 steps, thousands of pairs)."""

    ensemble: int = 5  # reward nets, each on its own pairs and initialisation; the reward is their mean
    hidden: int = 64  # two tanh layers (the size of the learner's and Algorithm 1's networks)
    snippet_steps: int = 50  # steps per snippet (shorter where an episode is shorter)
    pairs: int = 6000  # preference pairs per ensemble member
    steps: int = 2000  # Adam steps (all members at once)
    batch_pairs: int = 64  # pairs per member in one step
    learning_rate: float = 1e-4  # Adam
    weight_decay: float = 1e-4  # L2 on the nets' weights: the pairs are few for a 64-64 net
    holdout: float = 0.1  # fraction of pairs kept aside for the held-out preference accuracy
    # As Algorithm 1's: with q in [0, 1] the absorbing state's reward is the q-quantile of r over
    # the observed states (-1 = off: termination then pays 0 after the standardisation below).
    absorbing_quantile: float = -1.0
    clip_obs: float = 10.0  # normalised observations are clipped to +-clip_obs
    seed: int = 0  # seeds the pairs and the nets

    def __post_init__(self):
        for name in ("ensemble", "hidden", "snippet_steps", "pairs", "steps", "batch_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0 or self.weight_decay < 0 or not 0 <= self.holdout < 1 or self.clip_obs <= 0:
            raise ValueError("learning_rate and clip_obs must be > 0, weight_decay >= 0 and holdout in [0, 1)")
        if not self.absorbing_quantile <= 1:
            raise ValueError(f"absorbing_quantile must be <= 1 (or < 0 for off), got {self.absorbing_quantile}")
        check_range(self, "seed weight_decay", 0)  # the tests above let NaN through
        check_range(self, "learning_rate clip_obs", above=0)
        check_range(self, "hidden", high=MAX_WIDTH)  # wider, or a larger ensemble: a model every observer refuses
        check_range(self, "ensemble", high=MAX_ENSEMBLE)


class _Preferences:
    """Each ensemble member's preference pairs over the pooled, normalised states (the first
    ``n_held`` of each member's pairs held out), and the Bradley-Terry logits of a net on them."""

    def __init__(self, trajectories: list[Trajectory], cfg: TrexConfig, norm: RunningMeanStd):
        self.states = torch.as_tensor(
            np.concatenate([norm.normalize(t.observations, cfg.clip_obs) for t in trajectories]), dtype=torch.float32
        )
        rng = np.random.default_rng(cfg.seed)
        self.n_held = int(round(cfg.pairs * cfg.holdout))
        pairs = [preference_pairs(trajectories, cfg.pairs, cfg.snippet_steps, rng) for _ in range(cfg.ensemble)]
        self.idx = torch.as_tensor(np.stack([p[0] for p in pairs]))  # (E, P, 2, L)
        self.mask = torch.as_tensor(np.stack([p[1] for p in pairs]))  # (E, P, L)

    def logits(self, net: TrexNet, rows: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """(E, B, 2, L) rows, (E, B, L) mask -> (E, B, 2) summed predicted rewards."""
        E, d = rows.shape[0], self.states.shape[1]
        r = net.members(self.states[rows].reshape(E, -1, d)).reshape(rows.shape)
        return (r * m[:, :, None]).sum(-1)

    def held_out(self, net: TrexNet) -> tuple[float, float]:
        """(accuracy, loss) on the held-out pairs; NaN where none are held out."""
        if not self.n_held:
            return float("nan"), float("nan")
        z = self.logits(net, self.idx[:, : self.n_held], self.mask[:, : self.n_held])
        return float((z[..., 1] > z[..., 0]).float().mean()), float(
            torch.nn.functional.softplus(z[..., 0] - z[..., 1]).mean()
        )


def _fit_preferences(prefs: _Preferences, cfg: TrexConfig, should_stop: StopCheck, progress: Progress,
                     t0: float) -> tuple[TrexNet, torch.Tensor]:  # fmt: skip
    """The ensemble fitted with Adam on minibatches of its training pairs; (net, last loss)."""
    E, P = prefs.idx.shape[:2]
    torch.manual_seed(cfg.seed)
    net = TrexNet(E, prefs.states.shape[1], cfg.hidden)
    retain_freed_memory()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    members = torch.arange(E)[:, None]
    last_report, loss = time.perf_counter(), None
    for step in range(cfg.steps):
        check_stop(should_stop, step, cfg.steps, loss=loss)
        b = torch.randint(prefs.n_held, P, (E, cfg.batch_pairs), generator=g)
        z = prefs.logits(net, prefs.idx[members, b], prefs.mask[members, b])
        loss = torch.nn.functional.softplus(z[..., 0] - z[..., 1]).mean()  # -ln P(later preferred)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if progress is not None and time.perf_counter() - last_report >= 5.0:
            last_report = time.perf_counter()
            done = step + 1
            eta = eta_s(done, cfg.steps, last_report - t0)
            progress("preferences", last_report - t0, False, FitStep(done, cfg.steps, eta, loss=float(loss.detach())))
    return net, loss


def fit_trex(trajectories: list[Trajectory], cfg: TrexConfig, clone_cfg: Algorithm1Config | None = None,
             should_stop: StopCheck = None, clone: tuple | None = None,
             progress: Progress = None) -> RewardModelResult:  # fmt: skip
    """T-REX on K + 1 >= 2 observed policies' trajectories. ``clone``: (cloned-policy state, its
    RunningMeanStd) to reuse (e.g. an Algorithm 1 fit's on the same data); otherwise it is fitted
    with ``clone_cfg`` as Algorithm 1 fits it. States are normalised with the last policy's
    statistics, as Algorithm 1's reward model is."""
    trajectories = sorted(trajectories, key=lambda t: t.policy_index)
    if any(t.num_states or t.num_actions for t in trajectories):
        raise ValueError("T-REX here is for continuous observations")
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    if clone is None:
        clone = clone_policy(trajectories, clone_cfg or Algorithm1Config(), should_stop)
    cloned, norm = clone
    seconds["clone"] = time.perf_counter() - t0
    if progress is not None:
        progress("clone", seconds["clone"], True, None)
    t0 = time.perf_counter()
    prefs = _Preferences(trajectories, cfg, norm)
    net, loss = _fit_preferences(prefs, cfg, should_stop, progress, t0)
    with torch.no_grad():
        held_acc, held_loss = prefs.held_out(net)
        # The mean of the ensemble, standardised over the observed states: T-REX's level and scale
        # are arbitrary, and PPO's value fit is easier on a unit-scale reward.
        r_all = net(prefs.states[None])[0]
        offset, scale = float(r_all.mean()), float(r_all.std().clamp(min=1e-8))
        absorbing = 0.0
        if cfg.absorbing_quantile >= 0:
            absorbing = float(torch.quantile((r_all - offset) / scale, cfg.absorbing_quantile))
    seconds["preferences"] = time.perf_counter() - t0
    if progress is not None:
        progress("preferences", seconds["preferences"], True, None)
    arch = {"kind": "trex_state", "obs_dim": prefs.states.shape[1], "act_dim": trajectories[0].act_dim,
            "hidden": cfg.hidden, "ensemble": cfg.ensemble, "clip_obs": cfg.clip_obs, "reward_offset": offset,
            "reward_scale": 1.0 / scale, "absorbing_reward": absorbing,
            "improvements": len({t.policy_index for t in trajectories}) - 1}  # fmt: skip
    return RewardModelResult(
        reward_state={k: v.detach().clone() for k, v in net.state_dict().items()},
        architecture=arch,
        cloned_policy={k: v.cpu() for k, v in cloned.items()},
        obs_mean=norm.mean.copy(),
        obs_var=norm.var.copy(),
        obs_count=float(norm.count),
        policy_indices=sorted({int(t.policy_index) for t in trajectories}),
        losses={"preference": float(loss.detach()), "held_out_preference": held_loss, "held_out_accuracy": held_acc},
        seconds=seconds,
    )
