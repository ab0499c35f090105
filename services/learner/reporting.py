"""Epoch reporting: the running sums of an epoch's updates, and one row per epoch to
`metrics.csv`, TensorBoard and `LearnerMetrics` on the bus.

`CSV_FIELDS` is the one schema of `metrics.csv`; `d2sr plot` and `d2sr report` read its
columns by name.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import zenoh

from d2sr.core import atomic_file
from d2sr.core.config import LearnerConfig
from d2sr.core.methods import SPARSE
from d2sr.core.transport import reliable_publisher
from d2sr.v1.learner_pb2 import LearnerMetrics

log = logging.getLogger("d2sr.learner")

METRICS_FILE = "metrics.csv"
QUALITY_FIELDS = ("moved_episodes", "reached_episodes", "epoch_moved", "epoch_reached")
"""The replay's sample-quality indicators (empty moved columns where the env has no object)."""
CSV_FIELDS = (
    "epoch",
    "env_steps",
    "episodes",
    "updates",
    "test_success",
    "test_final_distance",
    "critic_loss",
    "actor_loss",
    "mean_q",
    "phase",
    "switched",
    "resets",
    "trigger",
    "wait_share",
    "updates_per_s",
    "updates_per_episode",
    "wall_time_s",
    "test_s",
    "weights_version",
    *QUALITY_FIELDS,
    "warmup_updates",
    "service_restarts",
)
TB_SCALARS = (
    "test_success",
    "test_final_distance",
    "critic_loss",
    "actor_loss",
    "mean_q",
    "wait_share",
    "updates_per_s",
)


class EpochStats:
    """Running counts of one epoch's updates, and their statistics, read once at its end.

    The updates' statistics (`TD3.update`: 0-d tensors on the learner's device) stay there: kept
    in order and stacked on the device every `STACK_EVERY` updates (one op for the block, not a
    few per update), then read in one copy by `summary`, since every read waits for the device to
    finish what it was given. The summary sums them in update order as Python floats, as the
    per-update reads did before (the same values, bit for bit): critic_loss and mean_q over every
    update, actor_loss over those with an actor step (the others' is NaN)."""

    STACK_EVERY = 64
    STATISTICS = ("critic_loss", "mean_q", "actor_loss")

    def __init__(self, wait_s: float, episodes: int) -> None:
        self.start = time.monotonic()
        self.start_wait_s = wait_s
        self.start_episodes = episodes
        self.updates = 0
        self.warmup_updates = 0
        """Of `updates`, those of a warm-up: beyond the rate, so not in updates_per_episode."""
        self._pending: list[torch.Tensor] = []
        """The `STATISTICS` of the updates since the last block, in order."""
        self._blocks: list[torch.Tensor] = []
        """Earlier updates' `STATISTICS`, stacked on the device, in order."""

    def add(self, metrics: Mapping[str, torch.Tensor], *, warmup: bool = False) -> None:
        """Count one update and keep its statistics where they are (nothing is read from the device)."""
        self.updates += 1
        self.warmup_updates += int(warmup)
        self._pending.extend(metrics[name] for name in self.STATISTICS)
        if len(self._pending) >= self.STACK_EVERY * len(self.STATISTICS):
            self._blocks.append(torch.stack(self._pending))
            self._pending = []

    def summary(self, wait_s: float, episodes: int) -> dict[str, float]:
        """The epoch's columns of a metrics row (losses, mean Q, wait share, rates)."""
        elapsed = max(time.monotonic() - self.start, 1e-9)
        new_episodes = episodes - self.start_episodes
        at_the_rate = self.updates - self.warmup_updates
        values = self._read()
        critic, mean_q, actor = (values[i :: len(self.STATISTICS)] for i in range(len(self.STATISTICS)))
        actor = [x for x in actor if not math.isnan(x)]
        return {
            "updates_per_episode": at_the_rate / new_episodes if new_episodes > 0 else math.nan,
            "critic_loss": sum(critic, 0.0) / len(critic) if critic else math.nan,
            "actor_loss": sum(actor, 0.0) / len(actor) if actor else math.nan,
            "mean_q": sum(mean_q, 0.0) / len(mean_q) if mean_q else math.nan,
            "wait_share": min(1.0, (wait_s - self.start_wait_s) / elapsed),
            "updates_per_s": self.updates / elapsed,
        }

    def _read(self) -> list[float]:
        """Every update's `STATISTICS`, flat and in order, in one copy from the device."""
        parts = [*self._blocks, torch.stack(self._pending)] if self._pending else self._blocks
        return torch.cat(parts).tolist() if parts else []


class Reporter:
    """Writes each epoch's row (the `CSV_FIELDS`) to metrics.csv, TensorBoard and the bus."""

    def __init__(
        self, cfg: LearnerConfig, session: zenoh.Session, key: str, *, fresh: bool, resumed_epoch: int = 0
    ) -> None:
        """`resumed_epoch`: the last epoch the resumed checkpoint holds; rows after it (written
        by a learner that died before it checkpointed them) are dropped, as the epochs are trained again."""
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir)
        self.csv_path = self.run_dir / METRICS_FILE
        if fresh and self.csv_path.exists():
            # A fresh run must not append to an earlier run's rows (a resumed one does).
            kept = self.csv_path.with_name(f"metrics.{time.strftime('%Y%m%d-%H%M%S')}.csv")
            self.csv_path.rename(kept)
            log.warning("fresh start in %s (no --resume): earlier metrics kept as %s", self.run_dir, kept.name)
        elif self.csv_path.exists():
            upgrade_header(self.csv_path)
            drop_rows_after(self.csv_path, resumed_epoch)
        self._publisher = reliable_publisher(session, key)
        self._tb = _summary_writer(self.run_dir / "tb")

    def epoch(self, row: dict[str, Any], phase: int) -> None:
        """Write, publish and log one epoch's row; `phase` is the RewardPhase that `row` names."""
        new = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        with open(self.csv_path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self._tb is not None:
            for name in TB_SCALARS:
                self._tb.add_scalar(f"learner/{name}", row[name], row["env_steps"])
            for name in QUALITY_FIELDS:
                if row[name] != "":
                    self._tb.add_scalar(f"replay/{name}", row[name], row["env_steps"])
            self._tb.add_scalar("learner/phase_sparse", float(phase == SPARSE), row["env_steps"])
            self._tb.flush()
        metrics = LearnerMetrics(
            epoch=row["epoch"],
            env_steps=row["env_steps"],
            episodes=row["episodes"],
            updates=row["updates"],
            test_success=row["test_success"],
            critic_loss=row["critic_loss"],
            actor_loss=row["actor_loss"],
            mean_q=row["mean_q"],
            phase=phase,  # type: ignore[arg-type]
            wait_share=row["wait_share"],
            wall_time_s=row["wall_time_s"],
            weights_version=row["weights_version"],
            updates_per_s=row["updates_per_s"],
            switched=bool(row["switched"]),
            method=self.cfg.rewards.method,
            run=self.cfg.run,
            test_final_distance=row["test_final_distance"],
            resets=row["resets"],
            trigger=row["trigger"],
            updates_per_episode=row["updates_per_episode"],
            reached_episodes=row["reached_episodes"],
            epoch_reached=row["epoch_reached"],
            warmup_updates=row["warmup_updates"],
            service_restarts=row["service_restarts"],
        )
        if row["moved_episodes"] != "":
            metrics.moved_episodes, metrics.epoch_moved = row["moved_episodes"], row["epoch_moved"]
        self._publisher.put(metrics.SerializeToString())
        self._log_line(row)  # last: who waits for this line finds the row written

    def _log_line(self, row: dict[str, Any]) -> None:
        log.info(
            "epoch %d/%d: env_steps=%d updates=%d test_success=%.2f dist=%.3f critic=%.4f actor=%.4f q=%.3f "
            "phase=%s wait=%.2f ups=%.1f",
            row["epoch"],
            self.cfg.switch.epochs,
            row["env_steps"],
            row["updates"],
            row["test_success"],
            row["test_final_distance"],
            row["critic_loss"],
            row["actor_loss"],
            row["mean_q"],
            row["phase"],
            row["wait_share"],
            row["updates_per_s"],
        )

    def close(self) -> None:
        self._publisher.undeclare()
        if self._tb is not None:
            self._tb.close()


def upgrade_header(path: Path) -> None:
    """Rewrite a resumed run's metrics.csv under today's CSV_FIELDS when it was written with an
    older schema (columns it lacks stay empty), so appended rows line up with the header."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) == CSV_FIELDS:
            return
        rows = list(reader)
    unknown = set(reader.fieldnames or ()) - set(CSV_FIELDS)
    if unknown:
        log.warning("%s: columns %s are not in today's schema; they are dropped", path, sorted(unknown))
    with atomic_file.replacing(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    log.info("%s: header upgraded to today's %d columns (%d rows kept)", path, len(CSV_FIELDS), len(rows))


def drop_rows_after(path: Path, epoch: int) -> None:
    """Drop metrics.csv's rows of epochs after `epoch`, so that none is written twice when a
    learner that died between an epoch's row and its checkpoint trains that epoch again."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    kept = [row for row in rows if not row.get("epoch") or int(row["epoch"]) <= epoch]
    if len(kept) == len(rows):
        return
    with atomic_file.replacing(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=reader.fieldnames or CSV_FIELDS)
        writer.writeheader()
        writer.writerows(kept)
    log.warning(
        "%s: %d row(s) after epoch %d dropped: the checkpoint resumed is of epoch %d, so they are trained again",
        path,
        len(rows) - len(kept),
        epoch,
        epoch,
    )


def _summary_writer(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency; keep training if it is broken
        log.warning("tensorboard is not importable: no TensorBoard events")
        return None
    return SummaryWriter(str(path))
