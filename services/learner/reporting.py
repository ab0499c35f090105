"""Epoch reporting: the running sums of an epoch's updates, and one row per epoch to
`metrics.csv`, TensorBoard and `LearnerMetrics` on the bus.

`EpochRow` is the one schema of an epoch: its fields are metrics.csv's columns, in order (`d2sr
plot`, `d2sr report` and the trackers read them by name), the `LearnerMetrics` fields of the same
names (tests/test_learner_reporting.py holds the two together) and, where marked, TensorBoard's
scalars.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import zenoh
from google.protobuf.descriptor import FieldDescriptor

from d2sr.core import atomic_file
from d2sr.core.config import LearnerConfig
from d2sr.core.methods import SPARSE
from d2sr.core.run_dir import METRICS_FILE
from d2sr.core.transport import reliable_publisher
from d2sr.v1.learner_pb2 import LearnerMetrics

log = logging.getLogger("d2sr.learner")


def _scalar(group: str) -> Any:
    """A field TensorBoard plots as `<group>/<name>` over env steps."""
    return field(metadata={"tensorboard": group})


@dataclass(frozen=True)
class EpochRow:
    """One epoch as trained, what fired at its end, and its test."""

    epoch: int
    env_steps: int
    episodes: int
    updates: int
    test_success: float = _scalar("learner")
    """Of the epoch's test episodes (NaN when a stop cut the test short)."""
    test_final_distance: float = _scalar("learner")
    critic_loss: float = _scalar("learner")
    actor_loss: float = _scalar("learner")
    mean_q: float = _scalar("learner")
    phase: str
    """The reward phase the epoch trained in: dense or sparse (the bus carries the RewardPhase)."""
    switched: int
    resets: int
    trigger: str
    """What switched or reset the run at the epoch's end or during it, and why; empty if nothing."""
    wait_share: float = _scalar("learner")
    updates_per_s: float = _scalar("learner")
    updates_per_episode: float
    wall_time_s: float
    test_s: float
    """What the test episodes cost the epoch (metrics.csv only)."""
    weights_version: int
    moved_episodes: int | None = _scalar("replay")
    """The replay's episodes so far that moved the object (None: the env has none; an empty cell)."""
    reached_episodes: int = _scalar("replay")
    epoch_moved: int | None = _scalar("replay")
    epoch_reached: int = _scalar("replay")
    warmup_updates: int
    service_restarts: int

    def csv_row(self) -> dict[str, Any]:
        return {k: "" if v is None else v for k, v in dataclasses.asdict(self).items()}

    def to_proto(self, phase: int, *, method: str, run: str) -> LearnerMetrics:
        """The bus's message: every field of the same name, `phase` the RewardPhase `self.phase` names."""
        metrics = LearnerMetrics(phase=phase, method=method, run=run)  # type: ignore[arg-type]
        by_name = LearnerMetrics.DESCRIPTOR.fields_by_name
        for name, value in dataclasses.asdict(self).items():
            target = by_name.get(name)
            if target is None or name == "phase" or value is None:
                continue
            setattr(metrics, name, bool(value) if target.type == FieldDescriptor.TYPE_BOOL else value)
        return metrics

    def scalars(self) -> dict[str, float]:
        """TensorBoard's scalars of the row: `<group>/<name>` for each marked field that has a value."""
        return {
            f"{f.metadata['tensorboard']}/{f.name}": getattr(self, f.name)
            for f in dataclasses.fields(self)
            if "tensorboard" in f.metadata and getattr(self, f.name) is not None
        }


CSV_FIELDS = tuple(f.name for f in dataclasses.fields(EpochRow))
"""metrics.csv's columns, in order."""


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

    def trigger_of(self, epoch: int) -> str | None:
        """The trigger column of epoch `epoch`'s row in metrics.csv (None: no such row)."""
        if not self.csv_path.exists():
            return None
        with open(self.csv_path, newline="") as f:
            return next((r.get("trigger", "") for r in csv.DictReader(f) if r.get("epoch") == str(epoch)), None)

    def epoch(self, row: EpochRow, phase: int) -> LearnerMetrics:
        """Write, publish and log one epoch's row; `phase` is the RewardPhase that `row` names.
        The message published (`d2sr status` shows it too)."""
        new = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        with open(self.csv_path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row.csv_row())
        if self._tb is not None:
            for name, value in row.scalars().items():
                self._tb.add_scalar(name, value, row.env_steps)
            self._tb.add_scalar("learner/phase_sparse", float(phase == SPARSE), row.env_steps)
            self._tb.flush()
        metrics = row.to_proto(phase, method=self.cfg.rewards.method, run=self.cfg.run)
        self._publisher.put(metrics.SerializeToString())
        self._log_line(row)  # last: who waits for this line finds the row written
        return metrics

    def _log_line(self, row: EpochRow) -> None:
        log.info(
            "epoch %d/%d: env_steps=%d updates=%d test_success=%.2f dist=%.3f critic=%.4f actor=%.4f q=%.3f "
            "phase=%s wait=%.2f ups=%.1f",
            row.epoch,
            self.cfg.switch.epochs,
            row.env_steps,
            row.updates,
            row.test_success,
            row.test_final_distance,
            row.critic_loss,
            row.actor_loss,
            row.mean_q,
            row.phase,
            row.wait_share,
            row.updates_per_s,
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
