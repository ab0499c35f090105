"""`d2sr export-log LOG.mcap --foxglove OUT.mcap --minari DIR`: an episode log as Foxglove plots
it, and as a Minari dataset for offline RL.

The replay's log holds one message per episode, its arrays as protobuf tensors: right for
reloading a replay, opaque to a plotting tool. The view has one JSON message per step on
`/d2sr/step`, stamped on a time axis (the episode's log time, steps 40 ms apart, Fetch's
control period), with plottable fields: gripper, object and goal positions, the action, the
reward (below), success and the distances. `deploy/foxglove/d2sr-steps.json` is a layout that
plots them. The Minari dataset holds the same episodes (Gymnasium-Robotics dict observations).

The log holds no rewards, only what they are computed from: each episode's gripper, achieved and
desired goals, and the phase the replay stored it with. So `--reward` chooses them: `stored` (the
reward of each episode's stored phase, as the learner first saw it: a D2S or D2SR log mixes dense
and sparse episodes), `sparse` (the env's own success reward) or `dense` (the run's dense reward)
for every episode. Each step of the view, each episode of the dataset and the dataset itself name
the reward they hold.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import re
import sys
import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro
import yaml
from mcap.writer import Writer

from d2sr.core import atomic_file, codec
from d2sr.core.config import ConfigError, DenseReward, parse_command
from d2sr.core.envs import ENVS, EnvSpec, register_robotics_envs
from d2sr.core.episode_log import CONFIG_METADATA, read_episodes, read_metadata
from d2sr.core.methods import DENSE, SPARSE, phase_name, reward_name
from d2sr.core.rewards import distances, reward
from d2sr.v1.episode_pb2 import Episode

RewardChoice = Literal["stored", "sparse", "dense"]
REWARD_TYPES: dict[str, str] = {"sparse": "sparse", "r1": "dense"}
"""The d2sr rewards that are a Fetch env's own `reward_type` (its dense reward is -d2, d2sr's r1)."""
MINARI_WARNINGS = r"`(code_permalink|author_email)` is set to None"
"""Minari's advice to link versioned code and an e-mail: a local export has neither to give."""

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
    """The phase whose reward `reward` is."""
    reward_name: str
    stored_phase: int
    """The phase the replay stored the episode with (an old log's unspecified one: sparse)."""


def step_arrays(episode: Episode, spec: EnvSpec, dense_reward: str, rewards: RewardChoice = "stored") -> StepArrays:
    """The episode's arrays, rewarded as `rewards` says (stored: by its stored phase)."""
    obs = codec.decode(episode.observation, "observation", dtype=np.float32)
    achieved = codec.decode(episode.achieved_goal, "achieved_goal", dtype=np.float32)
    goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
    gripper = obs[1:, slice(*spec.gripper)]
    stored = int(episode.stored_phase) or SPARSE
    phase = {"stored": stored, "sparse": SPARSE, "dense": DENSE}[rewards]
    name = reward_name(phase, dense_reward)
    d1, d2 = distances(gripper, achieved[1:], goal, has_object=spec.has_object)
    return StepArrays(
        observation=obs,
        achieved_goal=achieved,
        desired_goal=goal,
        action=codec.decode(episode.action, "action", dtype=np.float32),
        success=codec.decode(episode.is_success, "is_success", dtype=np.float32),
        reward=reward(name).of_states(obs[1:], achieved[1:], goal, spec),
        gripper_object_distance=d1,
        object_goal_distance=d2,
        phase=phase,
        reward_name=name,
        stored_phase=stored,
    )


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


def logged_dense_reward(path: Path) -> str | None:
    """The dense reward of the run that wrote the log (its d2sr.config metadata), if it says."""
    settings = read_metadata(path).get(CONFIG_METADATA) or {}
    try:
        return (yaml.safe_load(settings.get("replay", "")) or {}).get("dense_reward")
    except yaml.YAMLError:
        return None


def dense_reward_of(path: Path, dense_reward: str | None) -> str:
    """The dense reward that rewards `path`'s episodes: `dense_reward`, else the log's run's, else
    r3; ValueError, naming the log, if it cannot be computed here (a plug-in not installed)."""
    name = dense_reward or logged_dense_reward(path) or "r3"
    try:
        reward(name)
    except ValueError as err:  # PluginError included
        given = "--dense-reward" if dense_reward else "the log's run's dense reward"
        raise ValueError(
            f"{path}: {given} {name!r} cannot be computed here: {err} (install the package that provides it, "
            "or give --dense-reward)"
        ) from None
    return name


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


def logged_episodes(
    logs: list[Path], dense_reward: str | None, rewards: RewardChoice = "stored"
) -> Iterator[tuple[Episode, int, StepArrays]]:
    """(episode, log time, its arrays) of every valid episode of the logs, in order. Dense rewards
    are `dense_reward`, else the one the log's run was configured with, else r3 (the default)."""
    for path in logs:
        rewarded_by = dense_reward_of(path, dense_reward)
        for logged in read_episodes(path):
            try:
                episode = codec.parse(Episode, logged.data)
                arrays = step_arrays(episode, ENVS[episode.env_id], rewarded_by, rewards)
                yield episode, logged.log_time_ns, arrays
            except (codec.CodecError, KeyError, ValueError):
                continue  # what the replay itself would reject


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


@dataclass
class ExportLogConfig:
    """Write a Foxglove view of MCAP episode logs: one JSON message per step on /d2sr/step.

    Open OUT.mcap in Foxglove and import the layout deploy/foxglove/d2sr-steps.json to plot
    reward, success, distances and positions against time.

    Write a Minari dataset (offline RL) of them with --minari: the log holds the goals, not the
    rewards, so --reward chooses them (stored: each episode's as the replay stored it, a D2SR log
    mixing dense and sparse ones; sparse or dense: one reward for all).

    Examples:
      d2sr export-log runs/reach/episodes.mcap --foxglove reach-steps.mcap
      d2sr export-log runs/reach/episodes.mcap --minari datasets --dataset-id d2sr/reach/fetchreach-v0 --reward sparse
    """

    logs: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")]
    """Episode logs written by d2sr-replay --record."""
    foxglove: Path | None = None
    """Write the Foxglove view (an MCAP file) here."""
    minari: Path | None = None
    """Write a Minari dataset (offline RL) into this datasets folder (MINARI_DATASETS_PATH)."""
    dataset_id: str = "d2sr/episodes/fetch-v0"
    """The Minari dataset's id, NAMESPACE/NAME-vN."""
    reward: RewardChoice = "stored"
    """Rewards of the view and the dataset: stored (each episode's stored phase: dense before a switch, sparse after), sparse or dense (all episodes)."""
    dense_reward: DenseReward | None = None
    """The dense reward, of --reward dense and of episodes stored dense (default: the log's d2sr.config, else r3)."""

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
        try:
            episodes, messages = write_view(list(cfg.logs), cfg.foxglove, cfg.dense_reward, cfg.reward)
        except ValueError as err:
            print(f"d2sr export-log: error: {err}", file=sys.stderr)
            sys.exit(1)
        print(f"wrote {cfg.foxglove}: {messages:,} steps of {episodes:,} episodes on {TOPIC}")
    if cfg.minari is not None:
        try:
            episodes, total, counts = write_minari(
                list(cfg.logs), cfg.minari, cfg.dataset_id, cfg.dense_reward, cfg.reward
            )
        except ValueError as err:
            print(f"d2sr export-log: error: {err}", file=sys.stderr)
            sys.exit(1)
        print(
            f"wrote Minari dataset {cfg.dataset_id} in {cfg.minari}: {total:,} steps of {episodes:,} episodes;"
            f" rewards: {reward_summary(counts, cfg.reward)}"
        )
    sys.exit(0)
