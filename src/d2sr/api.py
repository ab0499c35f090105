"""The Python API: a trained policy out of a run, and its evaluation, without the services.

    import d2sr, gymnasium as gym
    policy = d2sr.load_policy("runs/reach")          # a run directory, checkpoint.pt or policy.pt
    env = gym.make(policy.env_id); obs, _ = env.reset(seed=1)
    for _ in range(env.spec.max_episode_steps):
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)

`load_policy` registers Gymnasium-Robotics' envs with Gymnasium, so `gym.make(policy.env_id)`
works. `predict` follows Stable-Baselines3's `predict(observation, state, episode_start,
deterministic) -> (actions, state)`: a Gymnasium-Robotics observation dict, one observation or a
batch (a vector env's), in; the actions, the run's normalisers applied inside as the actor
workers act, out. `evaluate` returns what `d2sr evaluate --json` prints.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from d2sr.actor.policy import Exploration, explore
from d2sr.core.config import ActorConfig
from d2sr.core.envs import ENVS, register_robotics_envs
from d2sr.core.run_dir import CHECKPOINT_FILE, locate_policy
from d2sr.core.shipped_policy import ShippedPolicy, ShippedPolicyError, read_policy
from d2sr.evaluation.config import EvaluateConfig, EvaluateError
from d2sr.evaluation.episodes import evaluate_policy
from d2sr.evaluation.policies import LoadedPolicy, worker_policy
from d2sr.evaluation.rendering import make_env
from d2sr.export.formats import EXPORTED

State = tuple[np.ndarray, ...] | None
"""Stable-Baselines3's recurrent state: this policy keeps none, and hands back what it is given."""


class PolicyError(RuntimeError):
    """A policy that cannot be loaded (no such file, not a d2sr policy, corrupt), or an
    observation it cannot act on; the message names the problem."""


class TrainedPolicy:
    """A trained D2SR actor and its observation and goal normalisers."""

    def __init__(self, shipped: ShippedPolicy, path: Path, run_dir: Path | None, seed: int = 0) -> None:
        self.shipped = shipped
        self.path = path
        """The file it was loaded from."""
        self.run_dir = run_dir
        """Its run directory, where it came from one (its evaluation records the run's seed)."""
        try:
            self._policy = worker_policy(shipped, path, "policy", np.random.default_rng(seed))
        except EvaluateError as err:
            raise PolicyError(str(err)) from None
        defaults = ActorConfig()  # the training exploration, for predict(deterministic=False)
        self._policy.exploration = Exploration(defaults.action_noise, defaults.random_eps)

    @property
    def env_id(self) -> str:
        return self.shipped.env_id

    @property
    def method(self) -> str:
        return self.shipped.method

    @property
    def epoch(self) -> int:
        return self.shipped.epoch

    @property
    def env_steps(self) -> int:
        return self.shipped.env_steps

    def predict(
        self,
        observation: Mapping[str, Any],
        state: State = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, State]:
        """(actions, state), as Stable-Baselines3's predict, for a Gymnasium-Robotics observation
        dict: `observation` [obs_dim] and `desired_goal` [goal_dim] give an action [act_dim], a
        batch of them ([B, obs_dim] and [B, goal_dim], a vector env's) actions [B, act_dim], in
        [-1, 1]. The policy's own actions (as evaluation acts), or with deterministic=False the
        actors' training exploration (Gaussian noise, random actions), drawn for each row. The
        policy keeps no state: `state` comes back as given, `episode_start` is not needed."""
        obs, goal = self._inputs(observation)
        if obs.ndim == 1:
            return self._policy.act(obs, goal, deterministic=deterministic), state
        actions = self._policy.mean_action(obs, goal)
        if not deterministic:
            for row, action in enumerate(actions):  # each row as one actor step
                actions[row] = explore(action, self._policy.exploration, self._policy.rng)
        return actions, state

    def _inputs(self, observation: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The observations and goals of `observation` as float32, one or a batch; PolicyError
        saying what shapes a policy of this env takes otherwise."""
        spec = ENVS[self.env_id]
        takes = (
            f"predict: a {self.env_id} policy takes a dict with 'observation' ({spec.obs_dim},) and "
            f"'desired_goal' ({spec.goal_dim},), or a batch of them, (B, {spec.obs_dim}) and (B, {spec.goal_dim})"
        )
        if isinstance(observation, np.ndarray):
            raise PolicyError(f"{takes}; got an array of shape {observation.shape}")
        if isinstance(observation, list | tuple):
            raise PolicyError(f"{takes}; got a {type(observation).__name__} (a batch is one dict of stacked arrays)")
        if not isinstance(observation, Mapping):
            raise PolicyError(f"{takes}; got a {type(observation).__name__}")
        missing = [repr(key) for key in ("observation", "desired_goal") if key not in observation]
        if missing:
            raise PolicyError(f"{takes}; got a dict without {' and '.join(missing)}")
        try:
            obs = np.asarray(observation["observation"], np.float32)
            goal = np.asarray(observation["desired_goal"], np.float32)
        except (TypeError, ValueError):
            raise PolicyError(f"{takes}; got values that are not arrays of numbers") from None
        one = obs.shape == (spec.obs_dim,) and goal.shape == (spec.goal_dim,)
        batch = obs.shape[1:] == (spec.obs_dim,) and goal.shape[1:] == (spec.goal_dim,) and obs.ndim == goal.ndim == 2
        if not one and not (batch and len(obs) == len(goal)):
            raise PolicyError(f"{takes}; got {obs.shape} and {goal.shape}")
        return obs, goal

    def __repr__(self) -> str:
        return f"TrainedPolicy({self.method} on {self.env_id}, epoch {self.epoch}, {self.env_steps:,} env steps, {self.path})"


def load_policy(path: str | Path, *, seed: int = 0) -> TrainedPolicy:
    """The policy in `path`: a run directory (its checkpoint.pt, else its shipped policy.pt), a
    checkpoint.pt or a policy file, as `d2sr evaluate` and `d2sr export` take them. Registers
    Gymnasium-Robotics' envs with Gymnasium, so that `gym.make(policy.env_id)` works. `seed`: of
    predict's exploration. PolicyError naming the problem."""
    path = Path(path)
    if path.name.endswith(EXPORTED):
        raise PolicyError(
            f"{path}: an exported policy (d2sr export), which onnxruntime or torch.jit.load runs and "
            f"d2sr evaluate {path} tests; load_policy takes a run directory, checkpoint.pt or policy.pt"
        )
    try:
        file = locate_policy(path)
        shipped = read_policy(file)
    except (ValueError, ShippedPolicyError) as err:
        raise PolicyError(str(err)) from None
    register_robotics_envs()
    return TrainedPolicy(shipped, file.path, file.run_dir, seed)


def evaluate(policy: TrainedPolicy, env_id: str | None = None, episodes: int = 100, seed: int = 0) -> dict[str, Any]:
    """Deterministic test episodes on fresh seeds, as `d2sr evaluate --json`: success rate with
    its 95 % Wilson interval, mean final distance, what acted. `env_id`: checked against the
    policy's (None: the policy's own). Nothing is written."""
    if env_id is not None and env_id != policy.env_id:
        raise PolicyError(f"the policy is of {policy.env_id}, not {env_id}")
    if episodes <= 0 or seed < 0:
        raise PolicyError(f"episodes must be > 0 and seed >= 0, got {episodes} and {seed}")
    cfg = EvaluateConfig(run_dir=policy.run_dir, episodes=episodes, seed=seed, env=policy.env_id)  # type: ignore[arg-type]
    source = "checkpoint" if policy.path.name == CHECKPOINT_FILE else "shipped"
    loaded = LoadedPolicy(
        ENVS[policy.env_id], source, policy.shipped.obs_noise, policy._policy, policy.shipped, run_dir=policy.run_dir
    )
    env = make_env(loaded.spec, video=False)
    try:
        return evaluate_policy(cfg, loaded, env)
    finally:
        env.close()
