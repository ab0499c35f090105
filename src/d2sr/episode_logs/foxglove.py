"""An episode log as Foxglove plots it: one JSON message per step on `/d2sr/step`, stamped on a
time axis (the episode's log time, steps 40 ms apart, Fetch's control period), with plottable
fields: gripper, object and goal positions, the action, the reward, success and the distances.
`deploy/foxglove/d2sr-steps.json` is a layout that plots them."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer

from d2sr.core import atomic_file
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.methods import phase_name
from d2sr.episode_logs.steps import RewardChoice, dense_reward_of, logged_episodes, step_arrays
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
        "phase": {"type": "string", "description": "reward phase of `reward` (--reward)"},
        "reward_name": {"type": "string", "description": "the reward table's entry: r1 .. r4 or sparse"},
        "stored_phase": {"type": "string", "description": "reward phase the episode is stored with"},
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
        "reward": {"type": "number", "description": "under reward_name, of the gripper and goals after the step"},
        "success": {"type": "number", "description": "is_success after the step (0 or 1)"},
        "gripper_object_distance": {"type": "number"},
        "object_goal_distance": {"type": "number"},
    },
}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def steps(
    episode: Episode, index: int, spec: EnvSpec, dense_reward: str, rewards: RewardChoice = "stored"
) -> Iterator[dict[str, Any]]:
    """The episode's steps as the view's messages."""
    a = step_arrays(episode, spec, dense_reward, rewards)
    gripper = a.observation[1:, slice(*spec.gripper)]
    for t in range(len(a.desired_goal)):
        yield {
            "episode": index,
            "actor_id": episode.actor_id,
            "step": t,
            "phase": phase_name(a.phase),
            "reward_name": a.reward_name,
            "stored_phase": phase_name(a.stored_phase),
            "gripper": _xyz(gripper[t]),
            "object": _xyz(a.achieved_goal[t + 1]),
            "goal": _xyz(a.desired_goal[t]),
            "action": [float(v) for v in a.action[t]],
            "reward": float(a.reward[t]),
            "success": float(a.success[t]),
            "gripper_object_distance": float(a.gripper_object_distance[t]),
            "object_goal_distance": float(a.object_goal_distance[t]),
        }


def write_view(
    logs: list[Path], out: Path, dense_reward: str | None, rewards: RewardChoice = "stored"
) -> tuple[int, int]:
    """The Foxglove view of `logs` in `out`; (episodes, steps) written."""
    episodes = messages = 0
    with atomic_file.replacing(out) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="d2sr export-log")
        schema = writer.register_schema("d2sr.Step", "jsonschema", json.dumps(STEP_SCHEMA).encode())
        channel = writer.register_channel(TOPIC, "json", schema)
        for path in logs:
            rewarded_by = dense_reward_of(path, dense_reward)
            for episode, end, _ in logged_episodes([path], dense_reward):
                rows = list(steps(episode, episodes, ENVS[episode.env_id], rewarded_by, rewards))
                for row in rows:
                    stamp = end - (len(rows) - 1 - row["step"]) * STEP_NS
                    writer.add_message(channel, log_time=stamp, publish_time=stamp, data=json.dumps(row).encode())
                episodes, messages = episodes + 1, messages + len(rows)
        writer.finish()
    return episodes, messages
