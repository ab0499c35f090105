"""Warm-ups after resets (docs/design.md §2, "Warm-up after a reset"): right after a reset the
learner asks the replay for U updates on the kept buffer while the actors pause.

The grant lives in the replay's memory, so the learner keeps a ledger of what it asked for and
what it is still owed (`WarmupLedger`, checkpointed with its own `state_dict`), and asks for that
rest again when it resumes or finds a restarted replay (`Warmups`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from d2sr.core.transport import TransportError

log = logging.getLogger("d2sr.learner")

PROGRESS_KEYS = {"warmup_updates": "updates", "warmup_owed": "owed", "warmup_grant": "grant", "warmup_lost": "lost"}
"""Where a checkpoint written before the ledger had a state of its own kept it: these keys of its
`progress`, by the ledger's field each fills."""

RequestWarmup = Callable[[int, int], object]
"""(updates, grant) -> the replay's acknowledgement; raises TransportError if none comes."""


@dataclass
class WarmupLedger:
    """The warm-up grants of one run: what was trained, what is owed, what was lost on the way."""

    updates: int = 0
    """Updates of warm-ups after resets (counted in the run's `updates` too)."""
    owed: int = 0
    """Warm-up updates granted after the last reset whose batches have not come yet: asked for
    again should the learner resume, or the replay restart, before they do."""
    grant: int = 0
    """The number of the last warm-up grant asked for (each a fresh one: 1, 2, ...)."""
    lost: int = 0
    """Warm-up batches the replay served but this learner never received (over the run)."""

    def next_grant(self) -> int:
        """The number the next warm-up grant goes by."""
        return self.grant + 1

    def granted(self, grant: int, updates: int) -> None:
        """The replay acknowledged grant `grant` of `updates`: all of them owed until they come."""
        self.grant, self.owed = grant, updates

    def count_batch(self, warmup: bool, grant: int) -> int:
        """Count a batch trained on: a warm-up one pays one owed update. A batch at the ratio
        (not a warm-up one) from the replay that holds this learner's last grant means that grant
        is spent, so what is still owed was served and lost on the way (a reply past its time-out,
        a batch dropped as malformed): the debt ends there, else a resume much later would pause
        the actors for it. A warm-up batch of that grant that still comes (replies can overtake
        each other) was not lost after all. Returns the warm-up batches found lost (0 mostly)."""
        if warmup:
            self.updates += 1
            if self.owed > 0:
                self.owed -= 1
            elif grant == self.grant and self.lost > 0:
                self.lost -= 1
            return 0
        if self.owed == 0 or grant != self.grant:
            return 0  # no debt, or a replay without this grant (restarted; the learner asks again)
        lost, self.owed = self.owed, 0
        self.lost += lost
        return lost

    def state_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_checkpoint(cls, state: dict[str, Any]) -> WarmupLedger:
        """The ledger of a checkpoint's state: its own entry, or the `progress` keys that held it
        before it had one (each absent one 0, as in checkpoints from before grants were numbered)."""
        if "warmup" in state:
            return cls(**state["warmup"])
        progress = state.get("progress", {})
        return cls(**{field: progress[key] for key, field in PROGRESS_KEYS.items() if key in progress})


class Warmups:
    """Asks the replay for the warm-up after each reset, and again for the rest of one a stop or a
    replay restart cut short; pays it off batch by batch in the ledger."""

    def __init__(self, updates_per_reset: int, ledger: WarmupLedger, request: RequestWarmup) -> None:
        self.updates_per_reset = updates_per_reset
        self.ledger = ledger
        self._request = request

    def after_reset(self) -> str:
        """Right after a reset: ask for the warm-up updates (none: ""); what happened, for the log
        line. A replay that does not answer costs the warm-up, not the run."""
        updates = self.updates_per_reset
        if updates <= 0:
            return ""
        if not self._grant(updates):
            return ", warm-up not granted"
        log.info("warm-up: %d updates on the kept buffer, actors paused meanwhile", updates)
        return f", warm-up of {updates} updates"

    def resume(self, cut_short_by: str) -> None:
        """A warm-up that a stop or a replay restart (`cut_short_by`) cut short: the rest of it,
        asked for again (a fresh replay holds no grant, and a resumed learner's replay may hold none)."""
        owed = self.ledger.owed
        if owed > 0 and self._grant(owed):
            log.info("warm-up goes on after %s: %d updates left, actors paused meanwhile", cut_short_by, owed)

    def count_batch(self, warmup: bool, grant: int) -> None:
        """A batch trained on, in the ledger; warm-up batches it finds lost on the way are logged."""
        if lost := self.ledger.count_batch(warmup, grant):
            log.warning(
                "warm-up grant %d is spent with %d of its batches not received (lost on the way, unless they "
                "come late): the warm-up makes %d updates fewer",
                grant,
                lost,
                lost,
            )

    def status(self) -> str:
        """The warm-up's part of the learner's status line ("" when nothing is owed or lost)."""
        ledger = self.ledger
        parts = [f"{ledger.owed} updates owed"] if ledger.owed else []
        parts += [f"{ledger.lost} batches lost on the way"] if ledger.lost else []
        return f"; warm-up: {', '.join(parts)}" if parts else ""

    def _grant(self, updates: int) -> bool:
        """Ask the replay for `updates` warm-up updates; owed (and checkpointed) until their
        batches arrive. False, and nothing owed, if it does not grant them."""
        grant = self.ledger.next_grant()
        try:
            self._request(updates, grant)
        except TransportError as err:
            log.warning("the replay did not grant the %d warm-up updates (%s): collecting at once", updates, err)
            self.ledger.owed = 0
            return False
        self.ledger.granted(grant, updates)
        return True
