"""The README's "Observing your own learner" examples, run as written (a smaller env and budget
swapped in) against a live observer: a user copying them gets what they say."""

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from lfl_nodes.nodes.common import overrides
from lfl_nodes.nodes.observer import ObserverNode

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
ENV = "InvertedPendulum-v5"  # obs 4, act 1: seconds where the README's HalfCheetah takes minutes


def section_blocks(lang: str) -> list[str]:
    text = README.read_text()
    section = text[text.index("## Observing your own learner") :]
    section = section[: section.index("\n## ", 1)]
    return re.findall(rf"```{lang}\n(.*?)```", section, re.S)


def python_examples() -> dict[str, str]:
    """{"python": the plain-Python learner, "sb3": its set-up lines + the SB3 block, "reward": ...}."""
    plain, sb3, reward = section_blocks("python")
    setup = plain[: plain.index("pub.wait_for_subscribers(1)")] + "pub.wait_for_subscribers(1)\n"
    return {"python": plain, "sb3": setup + sb3, "reward": reward}


def smaller(code: str, **subs: str) -> str:
    code = code.replace("HalfCheetah-v5", ENV)
    for old, new in subs.items():
        assert old in code, old  # the README changed under the test
        code = code.replace(old, new)
    return code


def test_the_readme_stays_short_and_its_examples_are_there():
    assert len(README.read_bytes()) <= 8000
    ex = python_examples()
    assert "LfLCallback(pub)" in ex["sb3"] and "pub.publish(k," in ex["python"] and "RecoveredReward(" in ex["reward"]
    (bash,) = section_blocks("bash")
    assert [line.split()[1] for line in bash.strip().splitlines()] == ["bag_import", "bag_observer", "observer_train"]


@pytest.mark.parametrize("example", ["python", "sb3"])
def test_the_readmes_learners_are_observed(example, graph, processes, tmp_path):
    obs = graph.add(ObserverNode(context=graph.context, parameter_overrides=overrides(
        env_id=ENV, output_dir=str(tmp_path / "obs"), fit_every=0)))  # fmt: skip
    if example == "python":  # 3 policies of 200 steps
        code = smaller(python_examples()["python"], **{"range(20)": "range(3)", "range(1000)": "range(200)"})
    else:  # SB3's defaults: 2,048 steps per rollout, so 3 policies
        code = smaller(python_examples()["sb3"], **{"100_000": "3 * 2048"})
    p = processes.start([sys.executable, "-c", code], example)
    assert processes.wait(p, timeout=300) == 0, processes.log(p)
    graph.wait_for(lambda: obs.buffer.complete_policies() == [0, 1, 2], 30, "three policies")
    steps = 200 if example == "python" else 2048
    assert all(t.num_steps == steps and t.observations.shape == (steps, 4) for t in obs.buffer.complete.values())
    assert sum(obs.buffer.rejected.values()) == 0


def test_the_readmes_reward_example_trains_sb3_on_the_recovered_reward(tmp_path):
    from stable_baselines3.common.callbacks import BaseCallback

    from lfl_nodes.core.algorithm1 import Algorithm1Config
    from lfl_nodes.core.checkpoint import save_checkpoint
    from lfl_nodes.core.ppo import PPOConfig, train
    from lfl_nodes.core.reward_fitting import fit_reward_model

    cfg = PPOConfig(env_id=ENV, num_updates=2, seed=0, num_envs=2, num_steps=256, num_minibatches=4)
    trajs = [u.trajectory for u in train(cfg)]
    tiny = Algorithm1Config(policy_steps=20, reward_init_steps=20, consistency_steps=20)
    header, weights, policy = fit_reward_model(trajs, "run", ENV, neural=tiny)
    header.version = 1
    path = save_checkpoint(tmp_path, header, weights, policy)
    seen = []

    class Record(BaseCallback):  # what SB3 collected at each step, before its own bootstrapping
        def _on_step(self) -> bool:
            obs = self.locals["obs_tensor"].cpu().numpy()
            seen.append((obs.copy(), self.locals["clipped_actions"].copy(), self.locals["rewards"].copy()))
            return True

    code = smaller(python_examples()["reward"], **{"out/fit/checkpoints/reward_v0001.json": str(path),
                                                   ".learn(100_000)": ".learn(2048, callback=RECORD)"})  # fmt: skip
    scope = {"RECORD": Record()}
    exec(code, scope)  # noqa: S102 - the README's own lines, in this process to look at what SB3 saw
    env = scope["env"]
    assert len(seen) == 2048
    obs, act, rew = (np.concatenate(x) for x in zip(*seen, strict=True))
    want = env.reward_fn(obs.astype(np.float32), act.astype(np.float32))
    assert np.allclose(rew, want, atol=1e-6) and np.std(rew) > 0  # the recovered reward, not the env's
