"""A dense reward for PointMassReach-v0 (`--dense-reward pointmass-progress`).

d2sr calls it on the next state of each transition, in batches, and on HER-relabelled goals as
well: `observation`, `achieved_goal` and `desired_goal` are [B, ...] float arrays and the result
is [B]. `low` and `high` bound each step's value, so the learner clips its TD target to the
return range they imply.
"""

from __future__ import annotations

import numpy as np

SCALE = 5.0
"""1 / the distance (m) at which the reward has fallen to 1 - tanh(1), about 0.24."""


def progress(*, observation: np.ndarray, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """1 - tanh(SCALE * ||achieved - desired||): 1 at the goal, towards 0 far from it."""
    distance = np.linalg.norm(achieved_goal - desired_goal, axis=-1)
    return 1.0 - np.tanh(SCALE * distance)


progress.low = 0.0  # type: ignore[attr-defined]
progress.high = 1.0  # type: ignore[attr-defined]
