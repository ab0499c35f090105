"""`d2sr export-log LOG.mcap --foxglove OUT.mcap --minari DIR`: the command's arguments; the
Foxglove view and the Minari dataset are `d2sr.episode_logs`'."""

from __future__ import annotations

import importlib.util
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from d2sr.core.config import ConfigError, DenseReward, parse_command
from d2sr.episode_logs.foxglove import TOPIC, write_view
from d2sr.episode_logs.minari_dataset import reward_summary, write_minari
from d2sr.episode_logs.steps import RewardChoice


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
        from d2sr.cli.episode_logs import check_mcap_files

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
