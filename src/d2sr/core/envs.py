"""The Fetch tasks d2sr supports and what the services need to know about them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym

ADROIT_NOTICE = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1 "
"""Start of the notice gymnasium-robotics 1.2.1 to 1.4.2 print on import (from
farama_notifications): three Adroit envs changed their rewards. d2sr runs none of them."""


def drop_adroit_notice() -> None:
    """Drop the Adroit notice before gymnasium-robotics is imported, so no command and no actor
    log prints it. Only that text: any other notice Farama publishes still prints. It is a print
    to stderr, not a warning, so no warning filter can reach it."""
    try:
        from farama_notifications import notifications
    except ImportError:  # gymnasium depends on it; without it there is nothing to drop
        return
    robotics = notifications.get("gymnasium_robotics")
    if isinstance(robotics, dict):
        for version in [v for v, text in robotics.items() if str(text).startswith(ADROIT_NOTICE)]:
            del robotics[version]


drop_adroit_notice()  # here, where d2sr imports gymnasium-robotics (the actors' forkserver too)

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


def register_robotics_envs() -> None:
    """Register gymnasium-robotics' envs with gymnasium (imported here, without the Adroit notice)."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """A real Gymnasium-Robotics env (MuJoCo), after checking the id is supported."""
    env_spec(env_id)
    register_robotics_envs()
    return gym.make(env_id, **kwargs)
