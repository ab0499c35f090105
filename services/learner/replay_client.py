"""The learner's requests to the replay, each answered with the replay's ReplayStats: its stats
(a learner waits for them at start-up), SetPhase (at start-up, at the switch, after a replay
restart) and Warmup (after a reset). The training batches come through the feeder (`feeder.py`).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import zenoh

from d2sr.core import codec
from d2sr.core.keys import Keys
from d2sr.core.methods import phase_name
from d2sr.core.transport import TransportError, query_one
from d2sr.v1.replay_pb2 import ReplayStats, SetPhase, Warmup

log = logging.getLogger("d2sr.learner")

ACK_TIMEOUT_S = 5.0
"""How long one SetPhase or Warmup waits for the replay's acknowledgement."""
SET_PHASE_ATTEMPTS = 3


class ReplayClient:
    """Requests to the run's replay, on the learner's session."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._session = session
        self._keys = keys

    def wait_for_stats(self, stop: threading.Event) -> ReplayStats | None:
        """The replay's stats, retrying (and saying so) until a replay answers; None if `stop` is set first."""
        last_log = -math.inf
        while not stop.is_set():
            try:
                return codec.parse(ReplayStats, query_one(self._session, self._keys.replay_stats, timeout_s=2.0))
            except (TransportError, codec.CodecError) as err:
                if time.monotonic() - last_log >= 10.0:
                    log.info("waiting for a replay on run %r (%s)", self._keys.run, err)
                    last_log = time.monotonic()
                stop.wait(0.5)
        return None

    def set_phase(self, phase: int, recompute: bool) -> ReplayStats:
        """SetPhase to the replay and its acknowledgement, retried; TransportError if it never comes."""
        payload = SetPhase(phase=phase, recompute=recompute).SerializeToString()  # type: ignore[arg-type]
        return self._acknowledged(
            self._keys.replay_phase, payload, f"SetPhase({phase_name(phase)})", SET_PHASE_ATTEMPTS
        )

    def request_warmup(self, updates: int, grant: int) -> ReplayStats:
        """Warmup(updates, grant) to the replay and its acknowledgement; TransportError if it never
        comes (a warm-up is not retried: one given late would pause actors in the middle of the phase)."""
        payload = Warmup(updates=updates, grant=grant).SerializeToString()
        return self._acknowledged(self._keys.replay_warmup, payload, f"Warmup({updates}, grant {grant})", 1)

    def _acknowledged(self, key: str, payload: bytes, what: str, attempts: int) -> ReplayStats:
        """A request to the replay and its ReplayStats acknowledgement, tried `attempts` times;
        TransportError if none comes."""
        last: Exception | None = None
        for attempt in range(1, attempts + 1):
            try:
                return codec.parse(ReplayStats, query_one(self._session, key, payload, ACK_TIMEOUT_S))
            except (TransportError, codec.CodecError) as err:
                last = err
                log.warning("%s attempt %d/%d failed: %s", what, attempt, attempts, err)
        raise TransportError(str(last))
