"""The one episode loop: the actor workers' training and test episodes and `d2sr evaluate`'s
run through `collect_episode`, so an evaluation measures the policy as the actors act with it
(Acme's environment loop, shared by its actors and evaluators, is the model).

It steps a Gymnasium-Robotics env for `spec.episode_steps` steps from a given seed and returns
the episode's arrays; who acts is a function of (observation, desired goal), and the caller
decides what the episode becomes (an `Episode` message, an `EvalResult`, an evaluation's counts).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from d2sr.core.envs import EnvSpec


@dataclass
class EpisodeArrays:
    """One finished episode of T steps: what a worker publishes, what an evaluation counts."""

    observation: np.ndarray  # [T+1, obs_dim]
    achieved_goal: np.ndarray  # [T+1, goal_dim]
    desired_goal: np.ndarray  # [T, goal_dim]
    action: np.ndarray  # [T, act_dim]
    is_success: np.ndarray  # [T]
    seed: int

    @property
    def final_distance(self) -> float:
        """||achieved goal - desired goal|| at the last step."""
        return float(np.linalg.norm(self.achieved_goal[-1] - self.desired_goal[-1]))

    @property
    def success(self) -> bool:
        """The paper's success: is_success at the episode's last step."""
        return bool(self.is_success[-1] > 0.5)


def _noisy(x: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    if scale <= 0.0:
        return x.astype(np.float32)
    return (x + rng.uniform(-scale, scale, x.shape)).astype(np.float32)


def collect_episode(
    env: gym.Env,
    spec: EnvSpec,
    act: Callable[[np.ndarray, np.ndarray], np.ndarray],
    *,
    seed: int,
    obs_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> EpisodeArrays | None:
    """Run one episode of spec.episode_steps steps from `env.reset(seed=seed)`.

    `act(observation, desired_goal)` gives the action. With obs_noise > 0, uniform noise in
    [-obs_noise, obs_noise] is added to observation and achieved goal (the paper's noise
    experiment): the policy sees the noisy values and they are what is recorded. Returns None
    if `should_stop()` turns true midway: the partial episode is dropped.
    """
    rng = rng if rng is not None else np.random.default_rng(seed)
    steps = spec.episode_steps
    obs = np.empty((steps + 1, spec.obs_dim), np.float32)
    achieved = np.empty((steps + 1, spec.goal_dim), np.float32)
    desired = np.empty((steps, spec.goal_dim), np.float32)
    actions = np.empty((steps, spec.act_dim), np.float32)
    success = np.empty(steps, np.float32)
    o, _ = env.reset(seed=seed)
    obs[0] = _noisy(o["observation"], obs_noise, rng)
    achieved[0] = _noisy(o["achieved_goal"], obs_noise, rng)
    for t in range(steps):
        if should_stop is not None and should_stop():
            return None
        desired[t] = o["desired_goal"]
        a = np.clip(np.asarray(act(obs[t], desired[t]), np.float32), -1.0, 1.0)
        actions[t] = a
        o, _, _, _, info = env.step(a)
        obs[t + 1] = _noisy(o["observation"], obs_noise, rng)
        achieved[t + 1] = _noisy(o["achieved_goal"], obs_noise, rng)
        success[t] = float(info["is_success"])
    return EpisodeArrays(obs, achieved, desired, actions, success, seed)
