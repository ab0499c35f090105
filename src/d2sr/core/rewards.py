"""The reward table of the D2SR paper (docs/design.md §1), vectorised over a leading batch axis.

Every reward is a function of the next state only: the gripper position, the achieved goal
(object position) and the goal. With grip = the gripper columns of the observation
(`EnvSpec.gripper`), obj = achieved goal and g = desired goal: d1 = ||grip - obj|| (0 for
FetchReach, which has no object), d2 = ||obj - g||. The sparse reward's threshold is the env's
success distance, `EnvSpec.distance_threshold` (defined once, in d2sr.core.envs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Array = np.ndarray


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

    def return_range(self, gamma: float) -> tuple[float, float]:
        """Bounds of the discounted return: the learner clips its TD target to them."""
        return self.low / (1.0 - gamma), self.high / (1.0 - gamma)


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


def reward(name: str) -> Reward:
    """A reward of the table by name, or an error naming the valid ones."""
    try:
        return REWARDS[name]
    except KeyError:
        raise ValueError(f"unknown reward {name!r}; one of: {', '.join(REWARDS)}") from None
