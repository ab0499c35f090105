"""The reward table of the D2SR paper (docs/design.md §1), vectorised over a leading batch axis.

Every reward is a function of the next state only: the gripper position, the achieved goal
(object position) and the goal. With grip = the gripper columns of the observation
(`EnvSpec.gripper`), obj = achieved goal and g = desired goal: d1 = ||grip - obj|| (0 for
FetchReach, which has no object), d2 = ||obj - g||. The sparse reward's threshold is the env's
success distance, `EnvSpec.distance_threshold` (defined once, in d2sr.core.envs).

Every reward of a run, the table's and a user's plug-in (`d2sr.core.plugins`: `--dense-reward
MODULE:NAME`), is found by `reward(name)` and computed from states by `of_states`: the
observation, achieved goal and goal of each row, with the env's facts.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from d2sr.core.plugins import REWARD_GROUP, RewardPlugin, call_reward, has_entry_point, is_reference, load_reward

Array = np.ndarray


class EnvFacts(Protocol):
    """What a reward needs to know of the env (an EnvSpec, or the replay's Shapes)."""

    @property
    def gripper(self) -> tuple[int, int]: ...
    @property
    def has_object(self) -> bool: ...
    @property
    def distance_threshold(self) -> float: ...


@dataclass(frozen=True)
class Reward:
    """One reward function of the table with the bounds of its per-step value."""

    name: str
    formula: str
    of_distances: Callable[[Array, Array, float], Array]
    """(d1, d2, threshold) -> reward; only the sparse reward uses the success threshold."""
    low: float
    high: float

    def __call__(
        self,
        gripper: Array,
        achieved: Array,
        goal: Array,
        *,
        threshold: float,
        has_object: bool = True,
    ) -> Array:
        """Reward of each row. `threshold` and `has_object` are the env spec's
        (`EnvSpec.distance_threshold`, `EnvSpec.has_object`): the table itself has no threshold."""
        d1, d2 = distances(gripper, achieved, goal, has_object=has_object)
        return self.of_distances(d1, d2, threshold).astype(np.float32, copy=False)

    def of_states(self, observation: Array, achieved: Array, goal: Array, env: EnvFacts) -> Array:
        """Reward of each row from its (next) observation, achieved goal and goal."""
        gripper = observation[..., slice(*env.gripper)]
        return self(gripper, achieved, goal, threshold=env.distance_threshold, has_object=env.has_object)

    def return_range(self, gamma: float) -> tuple[float, float]:
        """Bounds of the discounted return: the learner clips its TD target to them."""
        return return_range(self.low, self.high, gamma)


def return_range(low: float, high: float, gamma: float) -> tuple[float, float]:
    """The discounted return's bounds for per-step rewards in [low, high] (+-inf stays so)."""
    return low / (1.0 - gamma), high / (1.0 - gamma)


@dataclass(frozen=True)
class PluginReward:
    """A user's dense reward (`d2sr.core.plugins`), used as the table's are."""

    plugin: RewardPlugin

    @property
    def name(self) -> str:
        return self.plugin.found.ref

    @property
    def formula(self) -> str:
        return f"plug-in {self.plugin.found.target}"

    @property
    def low(self) -> float:
        return self.plugin.low

    @property
    def high(self) -> float:
        return self.plugin.high

    def of_states(self, observation: Array, achieved: Array, goal: Array, env: EnvFacts) -> Array:
        """The plug-in's reward of each row (float32), its result checked (PluginError if not
        `[B]`, float and finite)."""
        return call_reward(self.plugin, observation, achieved, goal)

    def return_range(self, gamma: float) -> tuple[float, float]:
        return return_range(self.low, self.high, gamma)


def distances(gripper: Array, achieved: Array, goal: Array, *, has_object: bool = True) -> tuple[Array, Array]:
    """(d1, d2) of docs/design.md §1, each of shape gripper.shape[:-1]."""
    gripper, achieved, goal = (np.asarray(x, dtype=np.float64) for x in (gripper, achieved, goal))
    d2 = np.linalg.norm(achieved - goal, axis=-1)
    d1 = np.linalg.norm(gripper - achieved, axis=-1) if has_object else np.zeros_like(d2)
    return d1, d2


REWARDS: dict[str, Reward] = {
    r.name: r
    for r in (
        Reward("r1", "-d2", lambda d1, d2, _: -d2, low=-np.inf, high=0.0),
        Reward("r2", "-d1 - d2", lambda d1, d2, _: -d1 - d2, low=-np.inf, high=0.0),
        Reward("r3", "(1 - tanh d1) + (1 - tanh d2)", lambda d1, d2, _: 2.0 - np.tanh(d1) - np.tanh(d2), 0.0, 2.0),
        Reward("r4", "1 - d1 - d2", lambda d1, d2, _: 1.0 - d1 - d2, low=-np.inf, high=1.0),
        Reward(
            "sparse",
            "-1 if d2 > threshold else 0",
            lambda d1, d2, threshold: -(d2 > threshold).astype(np.float64),
            low=-1.0,
            high=0.0,
        ),
    )
}
DENSE_REWARDS: tuple[str, ...] = ("r1", "r2", "r3", "r4")


def reward(name: str) -> Reward | PluginReward:
    """A reward by name: the table's (r1-r4, sparse), or a dense reward plug-in named MODULE:NAME
    or by its entry point (loaded once a process). ValueError naming the valid ones, or
    PluginError (a ValueError) naming what is wrong with the plug-in."""
    if name in REWARDS:
        return REWARDS[name]
    if is_reference(name) or has_entry_point(name, REWARD_GROUP):
        return _plugin_reward(name)
    raise ValueError(
        f"unknown reward {name!r}; one of: {', '.join(REWARDS)}, or a plug-in (MODULE:NAME, or an installed "
        "package's entry point in group d2sr.rewards)"
    )


@functools.cache
def _plugin_reward(name: str) -> PluginReward:
    return PluginReward(load_reward(name))
