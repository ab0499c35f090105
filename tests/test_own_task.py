"""Bringing your own task (docs/design.md §1, "Your own task"): a dense reward plug-in is what the
replay hands the learner and what its critic learns, and the worked example package
(examples/own-task), installed with pip as a user would, trains under `d2sr train` by its entry
points alone, recorded in config.yaml and the episode log with its package's version."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from support.data import make_episode, random_arrays
from support.processes import TINY
from support.processes import run_d2sr as d2sr

from d2sr.core.config import LearnerConfig, ReplayConfig
from d2sr.core.envs import env_spec
from d2sr.core.episode_log import PLUGINS_METADATA, read_metadata
from d2sr.core.keys import Keys
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.learner.feeder import decode_batch
from d2sr.learner.learner import train_step
from d2sr.learner.td3 import TD3, TD3Params
from d2sr.replay.state_machine import ReplayStateMachine

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "own-task"
CONSTANT = """
import numpy as np

def one(*, observation, achieved_goal, desired_goal):
    return np.ones(len(observation))
one.low = one.high = 1.0

def zero(*, observation, achieved_goal, desired_goal):
    return np.zeros(len(observation))
zero.low = zero.high = 0.0
"""


def mean_q_after_training(dense_reward: str, updates: int = 150) -> tuple[float, np.ndarray]:
    """Mean Q of the last of `updates` TD3 updates on batches the replay rewards by
    `dense_reward` (FetchPush, batch 64), and the rewards of the last batch."""
    env = "FetchPush-v4"
    replay = ReplayStateMachine(ReplayConfig.flat(run="own", env=env, dense_reward=dense_reward, min_size_to_sample=0,
                                     rate_limit=False, capacity=10_000))  # fmt: skip
    rng = np.random.default_rng(0)
    for i in range(4):
        episode = make_episode(random_arrays(rng, env), env_id=env, index=i)
        assert replay.ingest(Keys("own").episodes(episode.actor_id), episode.SerializeToString())
    cfg = LearnerConfig.flat(env=env, dense_reward=dense_reward, hidden_sizes=(64, 64))
    spec = env_spec(env)
    torch.manual_seed(0)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg), torch.device("cpu"))
    obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
    clip = TargetClip.of("reward", dense_reward, cfg.gamma)
    for _ in range(updates):
        raw = decode_batch(replay.sample(64).SerializeToString(), spec, 64)
        stats = train_step(raw, td3, obs_norm, goal_norm, clip)
    return float(stats["mean_q"]), raw.reward


def test_a_plugin_reward_is_what_the_learner_trains_on_and_its_critic_learns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "constant_rewards.py").write_text(CONSTANT)
    monkeypatch.syspath_prepend(str(tmp_path))
    q_one, rewards_one = mean_q_after_training("constant_rewards:one")
    q_zero, rewards_zero = mean_q_after_training("constant_rewards:zero")
    assert np.all(rewards_one == 1.0) and np.all(rewards_zero == 0.0)  # the plug-in's, HER rows too
    # Bounds [1, 1]: every TD target is 1 / (1 - 0.98) = 50, and the critic climbs towards it;
    # bounds [0, 0]: every target is 0 and the critic stays near it.
    assert q_one > 5.0 and abs(q_zero) < 1.0, (q_one, q_zero)


@pytest.mark.slow
def test_the_example_package_installs_and_trains_an_epoch_by_its_entry_points(tmp_path: Path) -> None:
    pip = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", str(EXAMPLE)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert pip.returncode == 0, pip.stderr
    settings = tmp_path / "tiny.toml"
    settings.write_text(TINY)
    out = d2sr(
        "train", "--env-spec", "pointmass", "--dense-reward", "pointmass-progress", "--epochs", "1",
        "--actors", "1", "--runs-dir", str(tmp_path), "--run", "mine", "--config", str(settings), "--no-multicast",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    run = tmp_path / "mine"
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2  # the header and epoch 1
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    assert (recorded["train"]["env"], recorded["train"]["dense_reward"]) == ("PointMassReach-v0", "pointmass-progress")
    (start,) = recorded["provenance"]
    package = {"package": "d2sr-pointmass", "version": "0.1.0"}
    assert start["plugins"] == {
        "dense_reward": {"plugin": "d2sr_pointmass.rewards:progress", **package},
        "env_spec": {"plugin": "d2sr_pointmass:SPEC", **package},
    }
    assert read_metadata(run / "episodes.mcap")[PLUGINS_METADATA]["dense_reward.version"] == "0.1.0"
