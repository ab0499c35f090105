"""The learner's counters, and how the replay's running totals become them (the warm-up's
are in its ledger, `warmup.py`)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from d2sr.core.trigger import SamplesKind
from d2sr.learner.warmup import PROGRESS_KEYS
from d2sr.v1.replay_pb2 import PhaseQuality

log = logging.getLogger(__name__)

FILE_KEYS = {"pending_trigger": "fired"}
"""The checkpoint's `progress` key of each field stored under another name: the file's layout is
`d2sr.core.checkpoint.FORMAT`'s, whatever the fields are called."""

REBASE_EPISODES = 8
"""Batches of queries in flight may arrive slightly out of order, so their inserted-episode
totals can step back a little; a drop larger than this means the replay restarted."""


@dataclass(frozen=True)
class ReplayQuality:
    """The replay's sample-quality counts (PhaseQuality entries), per phase of insertion."""

    moved: dict[int, int] = field(default_factory=dict)
    """Episodes that moved the object, by phase (empty without an object)."""
    reached: dict[int, int] = field(default_factory=dict)
    """Episodes that ended at the goal, by phase."""

    @classmethod
    def of(cls, entries: Iterable[PhaseQuality]) -> ReplayQuality:
        moved, reached = {}, {}
        for entry in entries:
            if entry.HasField("moved"):
                moved[int(entry.phase)] = int(entry.moved)
            reached[int(entry.phase)] = int(entry.reached)
        return cls(moved, reached)

    def count(self, kind: SamplesKind, phase: int | None = None) -> int:
        """Episodes of `kind` in `phase` (None: all phases)."""
        counts = self.moved if kind == "moved" else self.reached
        return sum(counts.values()) if phase is None else counts.get(phase, 0)


@dataclass
class Progress:
    """Counters of one training run; checkpointed, so they continue across resumes."""

    phase: int
    epoch: int = 0
    """Epochs finished."""
    updates: int = 0
    """TD3 updates over the whole run (across resets and resumes)."""
    episodes: int = 0
    """Episodes inserted into the replay since the run started (this learner's count)."""
    prefill_episodes: int = 0
    """Of those, the first ones the replay stored before it could serve a batch (its minimum
    size): the rate limiter owes them no updates, so epoch 1 counts from after them (0: a run
    started before epochs counted from the prefill)."""
    env_steps: int = 0
    weights_version: int = 0
    switched: bool = False
    resets: int = 0
    switch_updates: int | None = None
    """`updates` at the switch, if any."""
    wall_time_s: float = 0.0
    """Training wall time of earlier sessions of this run (resumes add to it)."""
    last_test_success: float = float("nan")
    success_history: list[float] = field(default_factory=list)
    """Test success of every epoch (the triggers' input; NaN where no test came back)."""
    distance_history: list[float] = field(default_factory=list)
    """Mean final distance of every epoch."""
    segment_start: int = 0
    """Epochs finished when the current segment began (the start, the switch or the last reset)."""
    pending_trigger: str = ""
    """What switched or reset since the last epoch's row, for the next row's `trigger` column
    (checkpointed: a switch between two epoch ends, an operator's or a branch's, is not lost)."""
    moved_at_epoch: int = -1
    """The replay's episodes that moved the object at the last epoch's end (-1: not seen yet)."""
    reached_at_epoch: int = -1
    """The replay's episodes that reached the goal at the last epoch's end (-1: not seen yet)."""
    replay_episodes_seen: int | None = None
    """The replay's inserted-episode total last counted (None: none yet). Checkpointed: a resumed
    learner counts the episodes the replay stored after the checkpoint (`catch_up`)."""
    replay_transitions_seen: int | None = None
    """The replay's inserted-transition total last counted."""
    _redo_until: int = field(default=0, repr=False)
    """`updates` the next epoch end waits for (not checkpointed: `catch_up` sets it at a resume)."""
    quality: ReplayQuality = field(default_factory=ReplayQuality, repr=False)
    """The replay's sample-quality counts last seen (not checkpointed: the replay has them)."""

    def rebase(self, inserted_episodes: int, inserted_transitions: int) -> None:
        """Count from the replay's current totals on (count only what is inserted from now on)."""
        self.replay_episodes_seen, self.replay_transitions_seen = inserted_episodes, inserted_transitions

    def observe_replay(self, inserted_episodes: int, inserted_transitions: int) -> None:
        """Add what the replay inserted since the totals last seen."""
        seen_episodes, seen_transitions = self.replay_episodes_seen, self.replay_transitions_seen
        if seen_episodes is None or seen_transitions is None:
            self.rebase(inserted_episodes, inserted_transitions)
            return
        if inserted_episodes >= seen_episodes:
            self.episodes += inserted_episodes - seen_episodes
            self.env_steps += max(0, inserted_transitions - seen_transitions)
            self.rebase(inserted_episodes, max(inserted_transitions, seen_transitions))
        elif seen_episodes - inserted_episodes > REBASE_EPISODES:
            log.warning(
                "replay's inserted-episode total fell from %d to %d (replay restarted without the run's log?): "
                "counting from there",
                seen_episodes,
                inserted_episodes,
            )
            self.rebase(inserted_episodes, inserted_transitions)

    def catch_up(self, inserted_episodes: int, inserted_transitions: int, updates_per_episode: float, owed: int) -> int:
        """At the start: count the episodes the replay stored since the totals the checkpoint saw
        (none for a fresh run, or where the replay's totals fell), and hold the next epoch end
        until their updates and the `owed` warm-up ones are trained: the rate limiter gives back
        the updates lost since the checkpoint, and this learner re-does them. Returns the
        episodes counted."""
        before = self.episodes
        self.observe_replay(inserted_episodes, inserted_transitions)
        counted = self.episodes - before
        self._redo_until = self.updates + owed + round(counted * updates_per_episode) if counted else 0
        return counted

    def start_prefill(self, min_size_to_sample: int, stored_transitions: int, episode_steps: int) -> int:
        """A fresh run's prefill: the episodes the replay still needs before its first batch
        (ceil of the transitions missing to its minimum size over the episode length)."""
        missing = max(min_size_to_sample - stored_transitions, 0)
        self.prefill_episodes = -(-missing // episode_steps)
        return self.prefill_episodes

    def epoch_done(self, episodes_per_epoch: int) -> bool:
        """Whether the episodes inserted so far end the next epoch: `episodes_per_epoch` of them
        after the prefill, so every epoch is trained at the rate limiter's ratio (after a resume,
        once the updates lost since the checkpoint are re-done: `catch_up`)."""
        episodes = self.episodes >= self.prefill_episodes + (self.epoch + 1) * episodes_per_epoch
        return episodes and self.updates >= self._redo_until

    def observe_quality(self, entries: Sequence[PhaseQuality]) -> None:
        """The replay's sample-quality counts, from a batch or its stats; the first ones seen
        are where the epoch counts start (a fresh run or a branch)."""
        if entries:
            self.quality = ReplayQuality.of(entries)
        if self.moved_at_epoch < 0:
            self.moved_at_epoch, self.reached_at_epoch = self.quality.count("moved"), self.quality.count("reached")

    def epoch_quality(self) -> dict[str, int]:
        """The sample-quality columns of the epoch now ending (and its counts become the base)."""
        moved, reached = self.quality.count("moved"), self.quality.count("reached")
        if moved < self.moved_at_epoch or reached < self.reached_at_epoch:
            log.warning(
                "the replay's sample-quality counts fell (moved %d -> %d, reached %d -> %d): a replay restarted "
                "without its episode log; this epoch counts what it has stored since",
                self.moved_at_epoch,
                moved,
                self.reached_at_epoch,
                reached,
            )
            self.moved_at_epoch, self.reached_at_epoch = 0, 0
        row = {
            "moved_episodes": moved,
            "reached_episodes": reached,
            "epoch_moved": moved - self.moved_at_epoch,
            "epoch_reached": reached - self.reached_at_epoch,
        }
        self.moved_at_epoch, self.reached_at_epoch = moved, reached
        return row

    def record(self, what: str) -> None:
        """Note a switch or reset for the next epoch's `trigger` column."""
        self.pending_trigger = f"{self.pending_trigger}; {what}" if self.pending_trigger else what

    def take_trigger(self) -> str:
        """The `trigger` column of the epoch now ending: what switched or reset since the last row."""
        trigger, self.pending_trigger = self.pending_trigger, ""
        return trigger

    def state_dict(self) -> dict[str, Any]:
        return {FILE_KEYS.get(k, k): v for k, v in asdict(self).items() if not k.startswith("_") and k != "quality"}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Progress:
        """The counters of a checkpoint's `progress`; the warm-up keys that older checkpoints kept
        there are the ledger's (`WarmupLedger.from_checkpoint` reads them); `FILE_KEYS` name the
        fields the file stores under another key."""
        fields = {file_key: name for name, file_key in FILE_KEYS.items()}
        return cls(**{fields.get(k, k): v for k, v in state.items() if k not in PROGRESS_KEYS})
