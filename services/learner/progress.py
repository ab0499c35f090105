"""The learner's counters, and how the replay's running totals become them."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

log = logging.getLogger(__name__)

REBASE_EPISODES = 8
"""Batches of queries in flight may arrive slightly out of order, so their inserted-episode
totals can step back a little; a drop larger than this means the replay restarted."""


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
    # The replay's totals last seen: not checkpointed, re-based at every (re)start.
    _seen_episodes: int | None = field(default=None, repr=False)
    _seen_transitions: int | None = field(default=None, repr=False)

    def rebase(self, inserted_episodes: int, inserted_transitions: int) -> None:
        """Count from the replay's current totals on (count only what is inserted from now on)."""
        self._seen_episodes, self._seen_transitions = inserted_episodes, inserted_transitions

    def observe_replay(self, inserted_episodes: int, inserted_transitions: int) -> None:
        """Add what the replay inserted since the totals last seen."""
        if self._seen_episodes is None or self._seen_transitions is None:
            self.rebase(inserted_episodes, inserted_transitions)
            return
        if inserted_episodes >= self._seen_episodes:
            self.episodes += inserted_episodes - self._seen_episodes
            self.env_steps += max(0, inserted_transitions - self._seen_transitions)
            self.rebase(inserted_episodes, max(inserted_transitions, self._seen_transitions))
        elif self._seen_episodes - inserted_episodes > REBASE_EPISODES:
            log.warning(
                "replay's inserted-episode total fell from %d to %d (replay restarted?): counting from there",
                self._seen_episodes,
                inserted_episodes,
            )
            self.rebase(inserted_episodes, inserted_transitions)

    def state_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if not k.startswith("_")}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Progress:
        return cls(**state)
