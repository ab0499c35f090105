"""The Fetch tasks d2sr supports and what the services need to know about them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym

FETCH_GRIPPER: tuple[int, int] = (0, 3)
"""Columns [start, stop) of the gripper position in every Fetch observation."""
FETCH_DISTANCE_THRESHOLD = 0.05
"""Fetch's `distance_threshold`: success (and the sparse reward's 0) within 5 cm of the goal."""


@dataclass(frozen=True)
class EnvSpec:
    """Shapes and facts of one Fetch task: what the services and the rewards need to know."""

    env_id: str
    obs_dim: int
    goal_dim: int
    act_dim: int
    episode_steps: int
    has_object: bool
    """False for FetchReach: the reward's gripper-object distance d1 is then 0."""
    distance_threshold: float = FETCH_DISTANCE_THRESHOLD
    """Success distance of the achieved goal to the goal: the env's is_success and the sparse reward."""
    gripper: tuple[int, int] = FETCH_GRIPPER
    """Columns [start, stop) of the gripper position in the observation (the dense rewards' d1).
    A tuple, not a slice: slices are not hashable before Python 3.12, and a frozen dataclass hashes."""


# Checked against gymnasium-robotics 1.4.2; tests/test_envs.py compares with real envs.
ENVS: dict[str, EnvSpec] = {
    spec.env_id: spec
    for spec in (
        EnvSpec("FetchReach-v4", obs_dim=10, goal_dim=3, act_dim=4, episode_steps=50, has_object=False),
        EnvSpec("FetchPush-v4", obs_dim=25, goal_dim=3, act_dim=4, episode_steps=50, has_object=True),
        EnvSpec("FetchPickAndPlace-v4", obs_dim=25, goal_dim=3, act_dim=4, episode_steps=50, has_object=True),
    )
}


class UnknownEnvError(ValueError):
    pass


def env_spec(env_id: str) -> EnvSpec:
    """The spec of a supported env, or an error that lists the supported ones."""
    try:
        return ENVS[env_id]
    except KeyError:
        raise UnknownEnvError(f"unknown env {env_id!r}; supported: {', '.join(ENVS)}") from None


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """A real Gymnasium-Robotics env (MuJoCo), after checking the id is supported."""
    env_spec(env_id)
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, **kwargs)
