"""Prefetching sample client: keeps `prefetch` SampleRequests in flight to the replay so the
update loop finds a decoded batch waiting whenever the replay keeps up.

Credit scheme: `prefetch` credits exist; each in-flight query or decoded batch in the queue
holds one. A credit comes back when the training loop takes a batch, or when a query ends
without a usable one (error reply, time-out, stale phase), so memory stays bounded by
`prefetch` batches. Queries use Zenoh callbacks (no thread blocks on a reply); one issuer
thread turns returned credits into new queries, with a back-off after failures so a missing
replay is polled, not hammered.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from d2sr.core import codec
from d2sr.core.envs import EnvSpec
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.python_logging import RateLimitedLogger
from d2sr.v1.replay_pb2 import PhaseQuality, SampleBatch, SampleRequest

log = logging.getLogger(__name__)

SAMPLE_TIMEOUT_S = 30.0
"""The replay holds rate-limited requests; a query unanswered this long is re-issued."""
RETRY_BACKOFF_S = 0.5


@dataclass
class RawBatch:
    """A decoded SampleBatch (numpy, float32) with the replay's bookkeeping."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    goal: np.ndarray
    reward_phase: np.ndarray
    """[B] uint8: the RewardPhase whose reward produced each row (its TD target's clip)."""
    phase: int
    phase_epoch: int
    inserted_episodes: int
    inserted_transitions: int
    quality: tuple[PhaseQuality, ...] = ()
    """The replay's sample-quality counts when it drew the batch."""
    warmup: bool = False
    """Served by a warm-up grant, beyond the rate limiter's ratio."""
    warmup_grant: int = 0
    """The number of the warm-up grant the replay held when it drew the batch (0: none)."""


def decode_batch(payload: bytes, spec: EnvSpec, batch_size: int) -> RawBatch:
    """A SampleBatch payload checked field by field (dtype, exact shape, finite); CodecError otherwise."""
    msg = codec.parse(SampleBatch, payload)
    b, o, g, a = batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim

    def get(field: str, shape: tuple[int, ...]) -> np.ndarray:
        return codec.decode(getattr(msg, field), f"SampleBatch.{field}", dtype=np.float32, shape=shape, finite=True)

    if msg.HasField("reward_phase"):
        reward_phase = codec.decode(msg.reward_phase, "SampleBatch.reward_phase", dtype=np.uint8, shape=(b,))
        if not np.isin(reward_phase, (DENSE, SPARSE)).all():
            raise codec.CodecError(
                "SampleBatch.reward_phase", "values other than dense (1) and sparse (2)", "bad_value"
            )
    else:  # a replay that does not say: every row has the batch's phase
        reward_phase = np.full(b, msg.phase, np.uint8)
    return RawBatch(
        obs=get("observation", (b, o)),
        action=get("action", (b, a)),
        reward=get("reward", (b,)),
        next_obs=get("next_observation", (b, o)),
        goal=get("goal", (b, g)),
        reward_phase=reward_phase,
        phase=int(msg.phase),
        phase_epoch=int(msg.phase_epoch),
        inserted_episodes=int(msg.inserted_episodes),
        inserted_transitions=int(msg.inserted_transitions),
        quality=tuple(msg.quality),
        warmup=msg.warmup,
        warmup_grant=int(msg.warmup_grant),
    )


class Feeder:
    """Batches from the replay's sample queryable, prefetched, with stale-phase filtering."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        spec: EnvSpec,
        batch_size: int,
        prefetch: int,
        phase: int,
        min_phase_epoch: int = 0,
        timeout_s: float = SAMPLE_TIMEOUT_S,
        *,
        learner_start: int = 0,
        ratio_updates: Callable[[], int] = lambda: 0,
    ) -> None:
        """`learner_start` and `ratio_updates` (the updates at the ratio trained so far) go with
        every request, so the replay's rate limiter counts what this learner trained."""
        self._session = session
        self._key = key
        self._spec = spec
        self._batch_size = batch_size
        self._learner_start = learner_start
        self._ratio_updates = ratio_updates
        self._timeout_s = timeout_s
        self._prefetch = prefetch
        self._credits: queue.Queue[float] = queue.Queue()  # each item: not-before monotonic time
        self._batches: queue.Queue[RawBatch] = queue.Queue()
        self._lock = threading.Lock()
        self._phase = phase
        self._min_phase_epoch = min_phase_epoch
        self._stop = threading.Event()
        self._cancel = zenoh.CancellationToken()
        self._thread = threading.Thread(target=self._issue_loop, name="feeder", daemon=True)
        self._rlog = RateLimitedLogger(log)
        self.counts: Counter[str] = Counter()
        """received, dropped_stale, phase_mismatch, timeout, error_reply, bad_batch, no_batch."""
        self.wait_s = 0.0
        """Total time `get` spent waiting for a batch."""
        self.wrong_phase_since_expect = 0
        """Batches of another phase since the last `expect`: up to `prefetch` are the queries in
        flight at a switch; more mean the replay is in the wrong phase (it restarted)."""

    # -- lifecycle --

    def start(self) -> None:
        for _ in range(self._prefetch):
            self._credits.put(0.0)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._cancel.cancel()
        self._thread.join(timeout=5)

    # -- training-loop side --

    def get(self, timeout_s: float) -> RawBatch | None:
        """The next batch of the current phase, or None after `timeout_s` (time counted as waiting)."""
        start = time.perf_counter()
        deadline = start + timeout_s
        try:
            while True:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    return None
                try:
                    batch = self._batches.get(timeout=remaining)
                except queue.Empty:
                    return None
                self._credits.put(0.0)
                if self._fresh(batch):
                    return batch
        finally:
            self.wait_s += time.perf_counter() - start

    def expect(self, phase: int, min_phase_epoch: int) -> int:
        """From now on accept only batches of `phase` drawn at `min_phase_epoch` or later; the
        queued ones are re-checked at once (dropped if stale). Returns how many were dropped."""
        with self._lock:
            self._phase, self._min_phase_epoch = phase, min_phase_epoch
            self.wrong_phase_since_expect = 0
        kept: list[RawBatch] = []
        dropped = 0
        while True:
            try:
                batch = self._batches.get_nowait()
            except queue.Empty:
                break
            if self._fresh(batch):
                kept.append(batch)
            else:
                dropped += 1
                self._credits.put(0.0)
        for batch in kept:
            self._batches.put(batch)
        return dropped

    @property
    def prefetch(self) -> int:
        return self._prefetch

    @property
    def queued(self) -> int:
        return self._batches.qsize()

    def _fresh(self, batch: RawBatch) -> bool:
        with self._lock:
            phase, min_epoch = self._phase, self._min_phase_epoch
            if batch.phase != phase:
                self.wrong_phase_since_expect += 1
        if batch.phase != phase:
            self.counts["phase_mismatch"] += 1
            return False
        if batch.phase_epoch < min_epoch:
            self.counts["dropped_stale"] += 1
            return False
        return True

    # -- Zenoh side --

    def _request(self) -> bytes:
        return SampleRequest(
            batch_size=self._batch_size, ratio_updates=self._ratio_updates(), learner_start=self._learner_start
        ).SerializeToString()

    def _issue_loop(self) -> None:
        while not self._stop.is_set():
            try:
                not_before = self._credits.get(timeout=0.2)
            except queue.Empty:
                continue
            delay = not_before - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            self._issue()

    def _issue(self) -> None:
        state = {"got": False, "stale": False}

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                if reply.ok is None:
                    text = reply.err.payload.to_string()
                    if text == "Timeout":  # Zenoh's own reply when nobody answered in time
                        self.counts["timeout"] += 1
                        self._rlog.warning("timeout", "no sample batch within %.0f s; re-issuing", self._timeout_s)
                    else:
                        self.counts["error_reply"] += 1
                        self._rlog.warning("error_reply", "replay refused a sample request: %s", text)
                    return
                if state["got"]:
                    return  # a second replay answered the same query; one batch per credit
                batch = decode_batch(reply.ok.payload.to_bytes(), self._spec, self._batch_size)
            except codec.CodecError as err:
                self.counts["bad_batch"] += 1
                self._rlog.warning(f"bad_batch:{err.reason}", "rejected a sample batch (%s): %s", err.reason, err)
                return
            except Exception:
                self.counts["bad_batch"] += 1
                log.exception("sample reply handler failed")
                return
            self.counts["received"] += 1
            if not self._fresh(batch):
                state["stale"] = True
                return
            state["got"] = True
            self._batches.put(batch)

        def on_done() -> None:
            if state["got"]:
                return  # the credit comes back when the training loop takes the batch
            if state["stale"]:
                self._credits.put(0.0)
                return
            self.counts["no_batch"] += 1
            self._rlog.warning(
                "no_batch", "no usable sample batch from %s (replay absent, busy or refusing); retrying", self._key
            )
            self._credits.put(time.monotonic() + RETRY_BACKOFF_S)

        try:
            self._session.get(
                self._key,
                zenoh.handlers.Callback(on_reply, on_done),
                payload=self._request(),
                timeout=self._timeout_s,
                cancellation_token=self._cancel,
            )
        except zenoh.ZError as err:
            self._rlog.warning("get_failed", "sample query failed: %s", err)
            self._credits.put(time.monotonic() + RETRY_BACKOFF_S)
