"""A logged episode's steps, rewarded as the replay rewards them: the log holds no rewards, only
what they are computed from (gripper, achieved and desired goals, the stored phase), so the
reward is chosen: each episode's stored phase's, the sparse one or the dense one for all."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import yaml

from d2sr.core import codec
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.episode_log import CONFIG_METADATA, read_episodes, read_metadata
from d2sr.core.methods import DENSE, SPARSE, reward_name
from d2sr.core.rewards import distances, reward
from d2sr.v1.episode_pb2 import Episode

RewardChoice = Literal["stored", "sparse", "dense"]


@dataclass(frozen=True)
class StepArrays:
    """One logged episode's steps, rewarded as the replay rewards them: transition t by the
    gripper and achieved goal after the step, against the step's goal."""

    observation: np.ndarray
    """[T+1, obs_dim]"""
    achieved_goal: np.ndarray
    """[T+1, goal_dim]"""
    desired_goal: np.ndarray
    """[T, goal_dim]"""
    action: np.ndarray
    success: np.ndarray
    reward: np.ndarray
    gripper_object_distance: np.ndarray
    object_goal_distance: np.ndarray
    phase: int
    """The phase whose reward `reward` is."""
    reward_name: str
    stored_phase: int
    """The phase the replay stored the episode with (an old log's unspecified one: sparse)."""


def step_arrays(episode: Episode, spec: EnvSpec, dense_reward: str, rewards: RewardChoice = "stored") -> StepArrays:
    """The episode's arrays, rewarded as `rewards` says (stored: by its stored phase)."""
    obs = codec.decode(episode.observation, "observation", dtype=np.float32)
    achieved = codec.decode(episode.achieved_goal, "achieved_goal", dtype=np.float32)
    goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
    gripper = obs[1:, slice(*spec.gripper)]
    stored = int(episode.stored_phase) or SPARSE
    phase = {"stored": stored, "sparse": SPARSE, "dense": DENSE}[rewards]
    name = reward_name(phase, dense_reward)
    d1, d2 = distances(gripper, achieved[1:], goal, has_object=spec.has_object)
    return StepArrays(
        observation=obs,
        achieved_goal=achieved,
        desired_goal=goal,
        action=codec.decode(episode.action, "action", dtype=np.float32),
        success=codec.decode(episode.is_success, "is_success", dtype=np.float32),
        reward=reward(name).of_states(obs[1:], achieved[1:], goal, spec),
        gripper_object_distance=d1,
        object_goal_distance=d2,
        phase=phase,
        reward_name=name,
        stored_phase=stored,
    )


def logged_dense_reward(path: Path) -> str | None:
    """The dense reward of the run that wrote the log (its d2sr.config metadata), if it says."""
    settings = read_metadata(path).get(CONFIG_METADATA) or {}
    try:
        return (yaml.safe_load(settings.get("replay", "")) or {}).get("dense_reward")
    except yaml.YAMLError:
        return None


def dense_reward_of(path: Path, dense_reward: str | None) -> str:
    """The dense reward that rewards `path`'s episodes: `dense_reward`, else the log's run's, else
    r3; ValueError, naming the log, if it cannot be computed here (a plug-in not installed)."""
    name = dense_reward or logged_dense_reward(path) or "r3"
    try:
        reward(name)
    except ValueError as err:  # PluginError included
        given = "--dense-reward" if dense_reward else "the log's run's dense reward"
        raise ValueError(
            f"{path}: {given} {name!r} cannot be computed here: {err} (install the package that provides it, "
            "or give --dense-reward)"
        ) from None
    return name


def logged_episodes(
    logs: list[Path], dense_reward: str | None, rewards: RewardChoice = "stored"
) -> Iterator[tuple[Episode, int, StepArrays]]:
    """(episode, log time, its arrays) of every valid episode of the logs, in order. Dense rewards
    are `dense_reward`, else the one the log's run was configured with, else r3 (the default)."""
    for path in logs:
        rewarded_by = dense_reward_of(path, dense_reward)
        for logged in read_episodes(path):
            try:
                episode = codec.parse(Episode, logged.data)
                arrays = step_arrays(episode, ENVS[episode.env_id], rewarded_by, rewards)
                yield episode, logged.log_time_ns, arrays
            except (codec.CodecError, KeyError, ValueError):
                continue  # what the replay itself would reject
