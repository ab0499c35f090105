"""`d2sr export-log LOG.mcap --foxglove OUT.mcap`: an episode log as Foxglove plots it.

The replay's log holds one message per episode, its arrays as protobuf tensors: right for
reloading a replay, opaque to a plotting tool. The view has one JSON message per step on
`/d2sr/step`, stamped on a time axis (the episode's log time, steps 40 ms apart, Fetch's
control period), with plottable fields: gripper, object and goal positions, the action, the
reward under the run's reward for the phase the episode is stored with, success and the
distances. `deploy/foxglove/d2sr-steps.json` is a layout that plots them.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
import yaml
from mcap.writer import Writer

from d2sr.core import codec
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


def steps(episode: Episode, index: int, spec: EnvSpec, dense_reward: str) -> Iterator[dict[str, Any]]:
    """The episode's steps as the view's messages; transition t is rewarded as the replay
    rewards it: gripper and achieved goal after the step, against the step's goal."""
    obs = codec.decode(episode.observation, "observation", dtype=np.float32)
    achieved = codec.decode(episode.achieved_goal, "achieved_goal", dtype=np.float32)
    goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
    action = codec.decode(episode.action, "action", dtype=np.float32)
    success = codec.decode(episode.is_success, "is_success", dtype=np.float32)
    gripper = obs[1:, slice(*spec.gripper)]
    phase = int(episode.stored_phase) or SPARSE
    rewards = reward(reward_name(phase, dense_reward))(
        gripper, achieved[1:], goal, threshold=spec.distance_threshold, has_object=spec.has_object
    )
    d1, d2 = distances(gripper, achieved[1:], goal, has_object=spec.has_object)
    for t in range(len(goal)):
        yield {
            "episode": index,
            "actor_id": episode.actor_id,
            "step": t,
            "phase": phase_name(phase),
            "gripper": _xyz(gripper[t]),
            "object": _xyz(achieved[t + 1]),
            "goal": _xyz(goal[t]),
            "action": [float(a) for a in action[t]],
            "reward": float(rewards[t]),
            "success": float(success[t]),
            "gripper_object_distance": float(d1[t]),
            "object_goal_distance": float(d2[t]),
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
    tmp = out.with_name(f".{out.name}.tmp")
    with open(tmp, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="d2sr export-log")
        schema = writer.register_schema("d2sr.Step", "jsonschema", json.dumps(STEP_SCHEMA).encode())
        channel = writer.register_channel(TOPIC, "json", schema)
        for path in logs:
            rewarded_by = dense_reward or logged_dense_reward(path) or "r3"
            for logged in read_episodes(path):
                try:
                    episode = codec.parse(Episode, logged.data)
                    spec = ENVS[episode.env_id]
                    rows = list(steps(episode, episodes, spec, rewarded_by))
                except (codec.CodecError, KeyError, ValueError):
                    continue  # what the replay itself would reject
                end = logged.log_time_ns
                for row in rows:
                    stamp = end - (len(rows) - 1 - row["step"]) * STEP_NS
                    writer.add_message(channel, log_time=stamp, publish_time=stamp, data=json.dumps(row).encode())
                episodes, messages = episodes + 1, messages + len(rows)
        writer.finish()
    tmp.replace(out)
    return episodes, messages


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
    foxglove: Path
    """The view's MCAP file to write."""
    dense_reward: DenseReward | None = None
    """Dense reward of the episodes stored dense (default: the log's d2sr.config, else r3)."""

    def validate(self) -> None:
        from d2sr.cli.logs import check_mcap_files

        check_mcap_files(self.logs)
        if not self.foxglove.parent.is_dir():
            raise ConfigError(f"--foxglove {self.foxglove}: no directory {self.foxglove.parent}")
        if self.foxglove.resolve() in {p.resolve() for p in self.logs}:
            raise ConfigError(f"--foxglove {self.foxglove}: that is an input log")


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ExportLogConfig, argv, prog="d2sr export-log")
    episodes, messages = write_view(list(cfg.logs), cfg.foxglove, cfg.dense_reward)
    print(f"wrote {cfg.foxglove}: {messages:,} steps of {episodes:,} episodes on {TOPIC}")
    sys.exit(0)
