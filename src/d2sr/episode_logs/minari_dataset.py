"""An episode log's episodes as a Minari dataset for offline RL (Gymnasium-Robotics dict
observations, actions, the chosen rewards, truncation at the time limit), each episode and the
dataset naming the reward they hold."""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from d2sr.core.envs import register_robotics_envs
from d2sr.core.methods import phase_name
from d2sr.core.rewards import reward
from d2sr.episode_logs.steps import RewardChoice, logged_episodes

REWARD_TYPES: dict[str, str] = {"sparse": "sparse", "r1": "dense"}
"""The d2sr rewards that are a Fetch env's own `reward_type` (its dense reward is -d2, d2sr's r1)."""


MINARI_WARNINGS = r"`(code_permalink|author_email)` is set to None"
"""Minari's advice to link versioned code and an e-mail: a local export has neither to give."""


@contextmanager
def quiet_minari() -> Iterator[None]:
    """Minari's dataset writer without MINARI_WARNINGS; its other warnings pass."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=MINARI_WARNINGS, category=UserWarning, module="minari")
        yield


def _episodes(n: int) -> str:
    return f"{n:,} episode{'' if n == 1 else 's'}"


def reward_summary(counts: Counter[str], rewards: RewardChoice) -> str:
    """What a dataset's rewards are, e.g. 'r2 for 2 episodes, sparse for 1 episode (--reward stored)'."""
    return ", ".join(f"{name} for {_episodes(n)}" for name, n in sorted(counts.items())) + f" (--reward {rewards})"


def write_minari(
    logs: list[Path], datasets: Path, dataset_id: str, dense_reward: str | None, rewards: RewardChoice = "stored"
) -> tuple[int, int, Counter[str]]:
    """The logs' episodes as a Minari dataset `dataset_id` under `datasets` (offline RL: dict
    observations, actions, rewards as `rewards` says, truncation at the time limit, is_success
    infos); (episodes, steps, episodes per reward) written. Each episode's attributes name its
    reward (`reward_name`, `reward_phase`) and the phase it was stored with (`stored_phase`); the
    dataset's metadata has `rewards` (the choice) and `reward_formulas`. ValueError for logs of
    more than one env or with no episode."""
    os.environ["MINARI_DATASETS_PATH"] = str(Path(datasets).resolve())
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    register_robotics_envs()
    buffers, envs, total, attributes = [], set(), 0, []
    for episode, _, a in logged_episodes(logs, dense_reward, rewards):
        envs.add(episode.env_id)
        steps = len(a.desired_goal)
        goals = np.concatenate([a.desired_goal, a.desired_goal[-1:]])  # the goal of the last observation too
        buffers.append(
            EpisodeBuffer(
                id=len(buffers),
                seed=int(episode.seed),
                observations={"observation": a.observation, "achieved_goal": a.achieved_goal, "desired_goal": goals},
                actions=a.action,
                rewards=[float(r) for r in a.reward],
                terminations=[False] * steps,  # Fetch tasks never terminate; they are cut at the time limit
                truncations=[False] * (steps - 1) + [True],
                infos={"is_success": np.concatenate([[0.0], a.success])},
            )
        )
        attributes.append(
            {
                "reward_name": a.reward_name,
                "reward_phase": phase_name(a.phase),
                "stored_phase": phase_name(a.stored_phase),
            }
        )
        total += steps
    if len(envs) != 1:
        raise ValueError(f"a Minari dataset holds one env; the logs have {sorted(envs) or 'no episode'}")
    counts = Counter(a["reward_name"] for a in attributes)
    spec = gym.spec(envs.pop())
    reward_type = REWARD_TYPES.get(next(iter(counts))) if len(counts) == 1 else None
    if reward_type is not None:  # the env's own reward: its spec says so, and rebuilds it
        spec = dataclasses.replace(spec, kwargs={**spec.kwargs, "reward_type": reward_type})
    formulas = {name: reward(name).formula for name in sorted(counts)}
    per_reward = "; ".join(f"{name} = {formulas[name]} for {_episodes(n)}" for name, n in sorted(counts.items()))
    description = (
        f"Episodes of d2sr episode logs: {', '.join(str(p) for p in logs)}. Rewards (--reward {rewards}):"
        f" {per_reward}; d1 is the gripper-object distance, d2 the object-goal distance. Each episode's"
        " reward_name and reward_phase attributes name its reward."
    )
    if reward_type is None and "reward_type" in spec.kwargs:
        description += f" The env spec's reward_type ({spec.kwargs['reward_type']}) is the env's own, not these."
    # eval_env is the env itself, as Minari takes it when none is given (and then warns that it did).
    with quiet_minari():
        dataset = minari.create_dataset_from_buffers(
            dataset_id, buffers, env=spec, eval_env=spec, algorithm_name="d2sr (TD3 + HER, dense-to-sparse switch)",
            author="d2sr export-log", data_format="hdf5", description=description,
        )  # fmt: skip
    dataset.storage.update_episode_metadata(attributes)
    dataset.storage.update_metadata({"rewards": rewards, "reward_formulas": formulas})
    return len(buffers), total, counts
