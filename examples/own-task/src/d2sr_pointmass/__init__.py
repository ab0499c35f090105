"""A point mass that reaches a goal in 3-D, registered with Gymnasium as `PointMassReach-v0`.

The env is goal-conditioned as Fetch's are: observations are a dict of `observation` (position
and velocity), `achieved_goal` (the position) and `desired_goal`; `info["is_success"]` says
whether the position is within 5 cm of the goal. An action in [-1, 1]^3 accelerates the mass.
`SPEC` tells d2sr the facts it needs (the gripper's columns: the position; no object).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from d2sr.core.envs import EnvSpec

ENV_ID = "PointMassReach-v0"
STEPS = 50
SUCCESS_DISTANCE = 0.05
DT, DRAG, ARENA = 0.05, 0.5, 0.3

SPEC = EnvSpec(ENV_ID, obs_dim=6, goal_dim=3, act_dim=3, episode_steps=STEPS, object_columns=None,
               distance_threshold=SUCCESS_DISTANCE, gripper=(0, 3), suite=__name__)  # fmt: skip
"""What d2sr needs to know of the env (`--env-spec pointmass`); `suite` is the module whose
import registers the env id."""


class PointMassReach(gym.Env):
    """Start at rest at the origin; the goal is uniform in a cube of side 2 * ARENA."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self) -> None:
        box = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict(
            {"observation": gym.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64),
             "achieved_goal": box, "desired_goal": box}
        )  # fmt: skip
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.position = np.zeros(3)
        self.velocity = np.zeros(3)
        self.goal = np.zeros(3)

    def _observe(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.concatenate([self.position, self.velocity]),
            "achieved_goal": self.position.copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.position, self.velocity = np.zeros(3), np.zeros(3)
        self.goal = self.np_random.uniform(-ARENA, ARENA, size=3)
        return self._observe(), {"is_success": 0.0}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.velocity = (1.0 - DRAG * DT) * self.velocity + DT * np.clip(action, -1.0, 1.0)
        self.position = self.position + DT * self.velocity
        distance = float(np.linalg.norm(self.position - self.goal))
        success = float(distance < SUCCESS_DISTANCE)
        # The env's own reward is sparse; d2sr ignores it and computes rewards from the states.
        return self._observe(), success - 1.0, False, False, {"is_success": success}


gym.register(ENV_ID, entry_point=PointMassReach, max_episode_steps=STEPS)
