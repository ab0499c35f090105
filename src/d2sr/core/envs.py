"""The goal-conditioned tasks d2sr knows and what the services need to know about them: the env
table (`ENVS`): Gymnasium-Robotics' four Fetch tasks and, with the `panda` extra, panda-gym's four
Panda tasks. A spec names the suite whose import registers its env id with Gymnasium."""

from __future__ import annotations

import importlib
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
"""Columns [start, stop) of the gripper position in every Fetch observation (and every Panda one)."""
FETCH_OBJECT: tuple[int, int] = (3, 6)
"""Columns [start, stop) of the object's position in a Fetch observation with an object."""
FETCH_DISTANCE_THRESHOLD = 0.05
"""Fetch's `distance_threshold`: success (and the sparse reward's 0) within 5 cm of the goal."""
ROBOTICS, PANDA = "gymnasium_robotics", "panda_gym"
"""The suites: the module whose import registers the env ids, and (for the error that says how to
get it) the pip requirement that installs it."""
SUITE_REQUIREMENT = {ROBOTICS: "gymnasium-robotics", PANDA: "d2sr[panda] (panda-gym, PyBullet)"}


@dataclass(frozen=True)
class EnvSpec:
    """Shapes and facts of one goal-conditioned task: what the services and the rewards need to know."""

    env_id: str
    obs_dim: int
    goal_dim: int
    act_dim: int
    episode_steps: int
    object_columns: tuple[int, int] | None
    """Columns [start, stop) of the object's position in the observation, or None for a task
    without an object (Reach: the reward's gripper-object distance d1 is then 0). Where there is
    one, the achieved goal is its position."""
    distance_threshold: float = FETCH_DISTANCE_THRESHOLD
    """Success distance of the achieved goal to the goal: the env's is_success and the sparse reward."""
    gripper: tuple[int, int] = FETCH_GRIPPER
    """Columns [start, stop) of the gripper position in the observation (the dense rewards' d1).
    A tuple, not a slice: slices are not hashable before Python 3.12, and a frozen dataclass hashes."""
    suite: str = ROBOTICS
    """The module whose import registers `env_id` with Gymnasium."""

    @property
    def has_object(self) -> bool:
        return self.object_columns is not None


def _fetch(env_id: str, obs_dim: int, has_object: bool) -> EnvSpec:
    return EnvSpec(env_id, obs_dim, 3, 4, 50, FETCH_OBJECT if has_object else None)


def _panda(env_id: str, obs_dim: int, act_dim: int, object_columns: tuple[int, int] | None) -> EnvSpec:
    # panda-gym's observation: the end effector's position and velocity, the finger width where
    # the gripper is not blocked (PickAndPlace: act_dim 4), then the object's position, rotation
    # and velocities; its distance_threshold is 0.05 as Fetch's.
    return EnvSpec(env_id, obs_dim, 3, act_dim, 50, object_columns, suite=PANDA)


# Checked against gymnasium-robotics 1.4.2 and panda-gym 3.0.7; tests/test_envs.py compares with real envs.
ENVS: dict[str, EnvSpec] = {
    spec.env_id: spec
    for spec in (
        _fetch("FetchReach-v4", 10, has_object=False),
        _fetch("FetchPush-v4", 25, has_object=True),
        _fetch("FetchSlide-v4", 25, has_object=True),
        _fetch("FetchPickAndPlace-v4", 25, has_object=True),
        _panda("PandaReach-v3", 6, 3, None),
        _panda("PandaPush-v3", 18, 3, (6, 9)),
        _panda("PandaSlide-v3", 18, 3, (6, 9)),
        _panda("PandaPickAndPlace-v3", 19, 4, (7, 10)),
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


class MissingSuiteError(ImportError):
    """The suite an env needs is not installed; the message says what to install."""


def register_suite(spec: EnvSpec) -> None:
    """Import the suite that registers `spec.env_id`, or say what to install."""
    if spec.suite == ROBOTICS:
        register_robotics_envs()
        return
    try:
        module = importlib.import_module(spec.suite)
    except ImportError as err:
        need = SUITE_REQUIREMENT.get(spec.suite, spec.suite)
        raise MissingSuiteError(f"{spec.env_id} needs {need}, which is not installed here ({err})") from err
    gym.register_envs(module)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """A real env of the table (MuJoCo, or PyBullet for Panda), after checking the id is supported."""
    spec = env_spec(env_id)
    register_suite(spec)
    return gym.make(env_id, **kwargs)
