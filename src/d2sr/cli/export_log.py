"""`d2sr export-log LOG.mcap --foxglove OUT.mcap --minari DIR`: an episode log as Foxglove plots
it, and as a Minari dataset for offline RL.

The replay's log holds one message per episode, its arrays as protobuf tensors: right for
reloading a replay, opaque to a plotting tool. The view has one JSON message per step on
`/d2sr/step`, stamped on a time axis (the episode's log time, steps 40 ms apart, Fetch's
control period), with plottable fields: gripper, object and goal positions, the action, the
reward under the run's reward for the phase the episode is stored with, success and the
distances. `deploy/foxglove/d2sr-steps.json` is a layout that plots them. The Minari dataset
holds the same episodes with the same rewards (Gymnasium-Robotics dict observations).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
import yaml
from mcap.writer import Writer

from d2sr.core import atomic_file, codec
from d2sr.core.config import ConfigError, DenseReward, parse_command
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.episode_log import CONFIG_METADATA, read_episodes, read_metadata
from d2sr.core.methods import SPARSE, phase_name, reward_name
from d2sr.core.rewards import distances, reward
from d2sr.v1.episode_pb2 import Episode

TOPIC = "/d2sr/step"
STEP_NS = 40_000_000
"""Fetch's control period (20 MuJoCo substeps of 2 ms), the time between two steps of the view."""

STEP_SCHEMA: dict[str, Any] = {
    "title": "d2sr.Step",
    "description": "One env step of a logged episode (d2sr export-log)",
    "type": "object",
    "properties": {
        "episode": {"type": "integer", "description": "index of the episode in the log"},
        "actor_id": {"type": "string"},
        "step": {"type": "integer"},
        "phase": {"type": "string", "description": "reward phase the episode is stored with"},
        **{
            name: {
                "type": "object",
                "properties": {axis: {"type": "number"} for axis in "xyz"},
                "description": what,
            }
            for name, what in (
                ("gripper", "gripper position after the step"),
                ("object", "achieved goal after the step: the object (the gripper for FetchReach)"),
                ("goal", "desired goal"),
            )
        },
        "action": {"type": "array", "items": {"type": "number"}},
        "reward": {"type": "number", "description": "under the run's reward of the stored phase"},
        "success": {"type": "number", "description": "is_success after the step (0 or 1)"},
        "gripper_object_distance": {"type": "number"},
        "object_goal_distance": {"type": "number"},
    },
}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


@dataclass(frozen=True)
class StepArrays:
    """One logged episode's steps, rewarded as the replay rewards them: transition t by the
    gripper and achieved goal after the step, against the step's goal."""

    observation: np.ndarray
    """[T+1, obs_dim]"""
    achieved_goal: np.ndarray
    """[T+1, goal_dim]"""
    desired_goal: np.ndarray
    """[T, goal_dim]"""
    action: np.ndarray
    success: np.ndarray
    reward: np.ndarray
    gripper_object_distance: np.ndarray
    object_goal_distance: np.ndarray
    phase: int


def step_arrays(episode: Episode, spec: EnvSpec, dense_reward: str) -> StepArrays:
    obs = codec.decode(episode.observation, "observation", dtype=np.float32)
    achieved = codec.decode(episode.achieved_goal, "achieved_goal", dtype=np.float32)
    goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
    gripper = obs[1:, slice(*spec.gripper)]
    phase = int(episode.stored_phase) or SPARSE
    env = {"threshold": spec.distance_threshold, "has_object": spec.has_object}
    d1, d2 = distances(gripper, achieved[1:], goal, has_object=spec.has_object)
    return StepArrays(
        observation=obs,
        achieved_goal=achieved,
        desired_goal=goal,
        action=codec.decode(episode.action, "action", dtype=np.float32),
        success=codec.decode(episode.is_success, "is_success", dtype=np.float32),
        reward=reward(reward_name(phase, dense_reward))(gripper, achieved[1:], goal, **env),
        gripper_object_distance=d1,
        object_goal_distance=d2,
        phase=phase,
    )


def steps(episode: Episode, index: int, spec: EnvSpec, dense_reward: str) -> Iterator[dict[str, Any]]:
    """The episode's steps as the view's messages."""
    a = step_arrays(episode, spec, dense_reward)
    gripper = a.observation[1:, slice(*spec.gripper)]
    for t in range(len(a.desired_goal)):
        yield {
            "episode": index,
            "actor_id": episode.actor_id,
            "step": t,
            "phase": phase_name(a.phase),
            "gripper": _xyz(gripper[t]),
            "object": _xyz(a.achieved_goal[t + 1]),
            "goal": _xyz(a.desired_goal[t]),
            "action": [float(v) for v in a.action[t]],
            "reward": float(a.reward[t]),
            "success": float(a.success[t]),
            "gripper_object_distance": float(a.gripper_object_distance[t]),
            "object_goal_distance": float(a.object_goal_distance[t]),
        }


def logged_dense_reward(path: Path) -> str | None:
    """The dense reward of the run that wrote the log (its d2sr.config metadata), if it says."""
    settings = read_metadata(path).get(CONFIG_METADATA) or {}
    try:
        return (yaml.safe_load(settings.get("replay", "")) or {}).get("dense_reward")
    except yaml.YAMLError:
        return None


def write_view(logs: list[Path], out: Path, dense_reward: str | None) -> tuple[int, int]:
    """The Foxglove view of `logs` in `out`; (episodes, steps) written."""
    episodes = messages = 0
    with atomic_file.replacing(out) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="d2sr export-log")
        schema = writer.register_schema("d2sr.Step", "jsonschema", json.dumps(STEP_SCHEMA).encode())
        channel = writer.register_channel(TOPIC, "json", schema)
        for path in logs:
            rewarded_by = dense_reward or logged_dense_reward(path) or "r3"
            for episode, end, _ in logged_episodes([path], dense_reward):
                rows = list(steps(episode, episodes, ENVS[episode.env_id], rewarded_by))
                for row in rows:
                    stamp = end - (len(rows) - 1 - row["step"]) * STEP_NS
                    writer.add_message(channel, log_time=stamp, publish_time=stamp, data=json.dumps(row).encode())
                episodes, messages = episodes + 1, messages + len(rows)
        writer.finish()
    return episodes, messages


def logged_episodes(logs: list[Path], dense_reward: str | None) -> Iterator[tuple[Episode, int, StepArrays]]:
    """(episode, log time, its arrays) of every valid episode of the logs, in order."""
    for path in logs:
        rewarded_by = dense_reward or logged_dense_reward(path) or "r3"
        for logged in read_episodes(path):
            try:
                episode = codec.parse(Episode, logged.data)
                yield episode, logged.log_time_ns, step_arrays(episode, ENVS[episode.env_id], rewarded_by)
            except (codec.CodecError, KeyError, ValueError):
                continue  # what the replay itself would reject


def write_minari(logs: list[Path], datasets: Path, dataset_id: str, dense_reward: str | None) -> tuple[int, int]:
    """The logs' episodes as a Minari dataset `dataset_id` under `datasets` (offline RL: dict
    observations, actions, the run's rewards, truncation at the time limit, is_success infos);
    (episodes, steps) written. ValueError for logs of more than one env or with no episode."""
    os.environ["MINARI_DATASETS_PATH"] = str(Path(datasets).resolve())
    import gymnasium as gym
    import gymnasium_robotics
    import minari
    from minari.data_collector import EpisodeBuffer

    gym.register_envs(gymnasium_robotics)
    buffers, envs, total = [], set(), 0
    for episode, _, a in logged_episodes(logs, dense_reward):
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
        total += steps
    if len(envs) != 1:
        raise ValueError(f"a Minari dataset holds one env; the logs have {sorted(envs) or 'no episode'}")
    minari.create_dataset_from_buffers(
        dataset_id, buffers, env=envs.pop(), algorithm_name="d2sr (TD3 + HER, dense-to-sparse switch)",
        code_permalink=None, author="d2sr export-log", data_format="hdf5",
        description=f"Episodes of d2sr episode logs: {', '.join(str(p) for p in logs)}",
    )  # fmt: skip
    return len(buffers), total


@dataclass
class ExportLogConfig:
    """Write a Foxglove view of MCAP episode logs: one JSON message per step on /d2sr/step.

    Open OUT.mcap in Foxglove and import the layout deploy/foxglove/d2sr-steps.json to plot
    reward, success, distances and positions against time.

    Examples:
      d2sr export-log runs/reach/episodes.mcap --foxglove reach-steps.mcap
    """

    logs: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")]
    """Episode logs written by d2sr-replay --record."""
    foxglove: Path | None = None
    """Write the Foxglove view (an MCAP file) here."""
    minari: Path | None = None
    """Write a Minari dataset (offline RL) into this datasets folder (MINARI_DATASETS_PATH)."""
    dataset_id: str = "d2sr/episodes/fetch-v0"
    """The Minari dataset's id, NAMESPACE/NAME-vN."""
    dense_reward: DenseReward | None = None
    """Dense reward of the episodes stored dense (default: the log's d2sr.config, else r3)."""

    def validate(self) -> None:
        from d2sr.cli.logs import check_mcap_files

        check_mcap_files(self.logs)
        if self.foxglove is None and self.minari is None:
            raise ConfigError("give --foxglove OUT.mcap, --minari DATASETS_DIR, or both")
        if self.foxglove is not None:
            if not self.foxglove.parent.is_dir():
                raise ConfigError(f"--foxglove {self.foxglove}: no directory {self.foxglove.parent}")
            if self.foxglove.resolve() in {p.resolve() for p in self.logs}:
                raise ConfigError(f"--foxglove {self.foxglove}: that is an input log")
        if self.minari is not None:
            if importlib.util.find_spec("minari") is None or importlib.util.find_spec("h5py") is None:
                raise ConfigError("--minari needs minari and h5py: pip install 'd2sr[export]'")
            if not re.fullmatch(r"[\w.-]+(/[\w.-]+)*/[\w.-]+-v\d+", self.dataset_id):
                raise ConfigError(
                    f"--dataset-id {self.dataset_id!r}: expected NAMESPACE/NAME-vN, e.g. d2sr/push/fetchpush-v0"
                )
            if (self.minari / self.dataset_id).exists():
                raise ConfigError(f"--dataset-id {self.dataset_id}: {self.minari / self.dataset_id} exists")


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ExportLogConfig, argv, prog="d2sr export-log")
    if cfg.foxglove is not None:
        episodes, messages = write_view(list(cfg.logs), cfg.foxglove, cfg.dense_reward)
        print(f"wrote {cfg.foxglove}: {messages:,} steps of {episodes:,} episodes on {TOPIC}")
    if cfg.minari is not None:
        try:
            episodes, total = write_minari(list(cfg.logs), cfg.minari, cfg.dataset_id, cfg.dense_reward)
        except ValueError as err:
            print(f"d2sr export-log: error: {err}", file=sys.stderr)
            sys.exit(1)
        print(f"wrote Minari dataset {cfg.dataset_id} in {cfg.minari}: {total:,} steps of {episodes:,} episodes")
    sys.exit(0)
