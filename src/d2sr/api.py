"""The Python API: a trained policy out of a run, and its evaluation, without the services.

    import d2sr, gymnasium as gym
    policy = d2sr.load_policy("runs/reach")          # a run directory, checkpoint.pt or policy.pt
    env = gym.make(policy.env_id); obs, _ = env.reset(seed=1)
    for _ in range(env.spec.max_episode_steps): obs, reward, terminated, truncated, info = env.step(policy.predict(obs))

`predict` takes a Gymnasium-Robotics observation dict and returns the action, the run's
normalisers applied inside, as the actor workers act; `evaluate` returns what `d2sr evaluate
--json` prints.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from d2sr.actor.policy import Exploration
from d2sr.cli.evaluate import EvaluateConfig, EvaluateError, Loaded, evaluate_policy, make_env, worker_policy
from d2sr.core.config import ActorConfig
from d2sr.core.envs import ENVS
from d2sr.core.run_dir import CHECKPOINT_FILE, POLICY_FILE
from d2sr.core.shipped_policy import ShippedPolicy, ShippedPolicyError, from_run
from d2sr.core.shipped_policy import load_policy as read_policy_file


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

    def predict(self, observation: Mapping[str, Any], deterministic: bool = True) -> np.ndarray:
        """The action for a Gymnasium-Robotics observation dict (`observation` and
        `desired_goal`): the policy's own (deterministic, as evaluation acts) or, with
        deterministic=False, with the actors' training exploration (Gaussian noise, random actions)."""
        spec = ENVS[self.env_id]
        try:
            obs = np.asarray(observation["observation"], np.float32)
            goal = np.asarray(observation["desired_goal"], np.float32)
        except (KeyError, TypeError, IndexError) as err:
            raise PolicyError(
                f"predict takes an observation dict with 'observation' and 'desired_goal' ({err})"
            ) from None
        if obs.shape != (spec.obs_dim,) or goal.shape != (spec.goal_dim,):
            raise PolicyError(
                f"predict: a {self.env_id} policy takes observation ({spec.obs_dim},) and desired_goal "
                f"({spec.goal_dim},), got {obs.shape} and {goal.shape}"
            )
        return self._policy.act(obs, goal, deterministic=deterministic)

    def __repr__(self) -> str:
        return f"TrainedPolicy({self.method} on {self.env_id}, epoch {self.epoch}, {self.env_steps:,} env steps, {self.path})"


def load_policy(path: str | Path, *, seed: int = 0) -> TrainedPolicy:
    """The policy in `path`: a run directory (its checkpoint.pt, else its shipped policy.pt),
    a checkpoint.pt or a policy.pt. `seed`: of predict's exploration. PolicyError naming the problem."""
    path = Path(path)
    try:
        if path.is_dir():
            if (path / CHECKPOINT_FILE).is_file():
                return TrainedPolicy(from_run(path), path / CHECKPOINT_FILE, path, seed)
            if (path / POLICY_FILE).is_file():
                return TrainedPolicy(read_policy_file(path / POLICY_FILE), path / POLICY_FILE, path, seed)
            raise PolicyError(f"{path}: neither {CHECKPOINT_FILE} nor {POLICY_FILE} there (not a d2sr run directory)")
        if path.name == CHECKPOINT_FILE:
            return TrainedPolicy(from_run(path.parent), path, path.parent, seed)
        if not path.is_file():
            raise PolicyError(f"{path}: no such file or directory")
        return TrainedPolicy(read_policy_file(path), path, None, seed)
    except ShippedPolicyError as err:
        raise PolicyError(str(err)) from None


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
    loaded = Loaded(ENVS[policy.env_id], source, policy.shipped.obs_noise, policy._policy, policy.shipped)
    env = make_env(loaded.spec, video=False)
    try:
        return evaluate_policy(cfg, loaded, env)
    finally:
        env.close()
