"""The replay service on Zenoh: one worker thread owns the ReplayStateMachine; Zenoh callbacks only
copy payloads into a queue (docs/design.md §5; the wire contract is §7). One
exception, for latency: a sample query that finds the core idle is answered on the Zenoh
thread at once (a few hundred microseconds; see `_on_sample`), under the lock the worker holds
whenever it touches the core; one that finds it busy waits in its own queue, which the worker
serves before each queued event, so a flood of episodes never starves the learner.

- subscriber `episodes/*`: episodes in; rejected ones are counted by reason
- queryable `replay/sample`: SampleRequest -> SampleBatch; held while the rate limiter says
  wait and answered later from the worker; hostile requests get an error reply
- queryable `replay/stats`: -> ReplayStats; queryable `replay/phase`: SetPhase -> ReplayStats;
  queryable `replay/warmup`: Warmup -> ReplayStats
- put `replay/flow`: FlowControl when the pause signal flips and once a second
- liveliness token `alive/replay/<id>`
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import zenoh

from d2sr.core.methods import phase_name
from d2sr.core.plugins import PluginError
from d2sr.core.transport import process_ident, reliable_publisher
from d2sr.replay.state_machine import ReplayStateMachine, RequestError

log = logging.getLogger("d2sr.replay")

FLOW_INTERVAL_S = 1.0
STATS_LOG_INTERVAL_S = 10.0
PENDING_TIMEOUT_S = 30.0
"""A held sample query older than this is answered with an error: its getter (30 s timeout)
has given up and re-issued, so serving it would only burn samples nobody receives."""
QUEUE_SIZE = 4096


@dataclass
class _Pending:
    query: zenoh.Query
    batch_size: int
    since: float
    learner_start: int
    """The learner start that asked (0: one that does not say)."""


# The worker's events: what each Zenoh callback hands over (NamedTuples: cheap to build on the
# callback thread, immutable once queued).


class _EpisodeIn(NamedTuple):
    key: str
    payload: bytes


class _SampleIn(NamedTuple):
    query: zenoh.Query
    payload: bytes
    since: float
    """time.monotonic() at arrival: a held query's wait and expiry count from here."""


class _StatsIn(NamedTuple):
    query: zenoh.Query


class _PhaseIn(NamedTuple):
    query: zenoh.Query
    payload: bytes


class _WarmupIn(NamedTuple):
    query: zenoh.Query
    payload: bytes


class _Tick(NamedTuple):
    """Wakes the worker (a fast-path sample flipped the pause signal); carries nothing."""


_Event = _EpisodeIn | _SampleIn | _StatsIn | _PhaseIn | _WarmupIn | _Tick
_TICK = _Tick()


def _payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


class ReplayServer:
    def __init__(self, core: ReplayStateMachine, session: zenoh.Session) -> None:
        self.core = core
        self.session = session
        self.keys = core.keys
        self._events: queue.Queue[_Event] = queue.Queue(QUEUE_SIZE)
        self._pending: deque[_Pending] = deque()
        self._closing = threading.Event()
        self._last_flow = 0.0
        self._last_stats_log = time.monotonic()
        self._last_counts = (0, 0, time.monotonic())
        self._declared: list = []
        self._core_lock = threading.Lock()
        """Held by whoever touches the core: the worker, or a sample callback on the fast path."""
        self._queries: deque[_SampleIn] = deque()
        """Sample queries that found the core busy: served before the next queued event, so a
        flood of episodes cannot delay the learner (a batch needs no ordering against puts)."""
        self.failure: PluginError | None = None
        """The dense reward plug-in's error that stopped the service (no batch is served without
        the rewards it did not compute; the run stops, resumable)."""
        self._failed = threading.Event()

    # -- Zenoh side: copy and enqueue, never block long ----------------------------------

    def _enqueue(self, event: _Event) -> None:
        # A full queue means the worker is behind: wait (backpressure through BLOCK
        # congestion control), but give up when shutting down.
        while not self._closing.is_set():
            try:
                self._events.put(event, timeout=0.2)
                return
            except queue.Full:
                continue

    def _on_episode(self, sample: zenoh.Sample) -> None:
        self._enqueue(_EpisodeIn(str(sample.key_expr), sample.payload.to_bytes()))

    def _on_sample(self, query: zenoh.Query) -> None:
        payload, since = _payload(query), time.monotonic()
        # Fast path: waking the worker thread costs ~0.5 ms on a busy 2-core machine, several
        # times the sampling itself (B = 256: ~0.13 ms). Never waits for the lock: when the
        # worker is busy the query is queued as before.
        if self._core_lock.acquire(blocking=False):
            try:
                if self._closing.is_set():
                    return  # dropped unanswered, as a query arriving at shutdown always was
                data = self._admit(query, payload, since)
                limiter = self.core.limiter
                flips = (not limiter.can_insert(self.core.stored_transitions)) != limiter.paused
            except PluginError as err:
                self._fail(err)
                return
            except Exception:
                # As in the worker: a bug must not escape into Zenoh's thread; the query ends unanswered.
                log.exception("replay: serving a sample query failed")
                return
            finally:
                self._core_lock.release()
            if data is not None:
                self._reply(query, self.keys.replay_sample, data)
            if flips:  # the worker publishes the new pause signal (a put may block: not on this thread)
                self._wake()
            return
        self._queries.append(_SampleIn(query, payload, since))
        self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(queue.Full):  # a full queue: the worker is busy and ticks soon anyway
            self._events.put_nowait(_TICK)

    def _on_stats(self, query: zenoh.Query) -> None:
        self._enqueue(_StatsIn(query))

    def _on_phase(self, query: zenoh.Query) -> None:
        self._enqueue(_PhaseIn(query, _payload(query)))

    def _on_warmup(self, query: zenoh.Query) -> None:
        self._enqueue(_WarmupIn(query, _payload(query)))

    def declare(self) -> None:
        s = self.session
        keys = self.keys
        self._flow_pub = reliable_publisher(s, keys.replay_flow)
        self._declared = [
            s.declare_subscriber(keys.all_episodes, self._on_episode),
            s.declare_queryable(keys.replay_sample, self._on_sample, complete=True),
            s.declare_queryable(keys.replay_stats, self._on_stats, complete=True),
            s.declare_queryable(keys.replay_phase, self._on_phase, complete=True),
            s.declare_queryable(keys.replay_warmup, self._on_warmup, complete=True),
            self._flow_pub,
        ]
        self._token = s.liveliness().declare_token(keys.alive("replay", process_ident(self.core.cfg.id)))
        self._declared.append(self._token)

    # -- worker --------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """The worker loop: until `stop`, handle events, serve held queries, signal flow."""
        self._publish_flow()
        while not stop.is_set() and not self._failed.is_set():
            try:
                event = self._events.get(timeout=0.05)
            except queue.Empty:
                event = None
            with self._core_lock:
                handled = 0
                self._serve_queries()
                while event is not None:
                    self._handle(event)
                    self._serve_queries()
                    handled += 1
                    if handled >= 256:
                        break
                    try:
                        event = self._events.get_nowait()
                    except queue.Empty:
                        event = None
                self._serve_pending()
                self._tick()

    def _serve_queries(self) -> None:
        while self._queries:
            self._handle(self._queries.popleft())

    def _handle(self, event: _Event) -> None:
        try:
            if isinstance(event, _EpisodeIn):
                self.core.ingest(event.key, event.payload)
            elif isinstance(event, _SampleIn):
                data = self._admit(event.query, event.payload, event.since)
                if data is not None:
                    self._reply(event.query, self.keys.replay_sample, data)
                    self._update_flow()
            elif isinstance(event, _Tick):
                pass  # a fast-path sample will flip the pause signal: the loop's _tick publishes it
            elif isinstance(event, _StatsIn):
                self._reply(event.query, self.keys.replay_stats, self.core.stats().SerializeToString())
            elif isinstance(event, _PhaseIn | _WarmupIn):
                key = self.keys.replay_phase if isinstance(event, _PhaseIn) else self.keys.replay_warmup
                handler = self.core.set_phase if isinstance(event, _PhaseIn) else self.core.grant_warmup
                try:
                    stats = handler(event.payload)
                except RequestError as err:
                    self._reply_err(event.query, str(err))
                else:
                    self._reply(event.query, key, stats.SerializeToString())
                    self._update_flow()
        except PluginError as err:
            self._fail(err)
        except Exception:
            # A bug must not take the replay down with its data; it is logged with its trace.
            log.exception("replay: handling a %s event failed", type(event).__name__)

    def _fail(self, err: PluginError) -> None:
        """The dense reward plug-in failed on a batch: that batch is not served, and the service
        stops (`run` returns; the replay exits with status 2, which no supervisor retries)."""
        if self.failure is None:
            self.failure = err
            log.error("replay: %s; stopping: the run resumes from its checkpoint once the plug-in is fixed", err)
        self._failed.set()

    def _admit(self, query: zenoh.Query, payload: bytes, since: float) -> bytes | None:
        """A serialised SampleBatch to reply now, or None: refused (error replied) or held for
        the rate limiter (in `_pending`, served by the worker). Caller holds the core lock."""
        try:
            ask = self.core.parse_sample_request(payload)
        except RequestError as err:
            self._reply_err(query, str(err))
            return None
        if ask.new_start and self._pending:
            self._drop_superseded(ask.learner_start)
        if self._pending or not self.core.can_sample():
            self.core.limiter.stats.sample_waits += 1
            self._pending.append(_Pending(query, ask.batch_size, since, ask.learner_start))
            return None
        return self.core.sample(ask.batch_size).SerializeToString()

    def _drop_superseded(self, learner_start: int) -> None:
        """Held queries of an earlier learner start (a learner since restarted: nobody waits for
        them) are answered with an error, not served: a batch served to them would count as
        trained by the learner that follows."""
        kept: deque[_Pending] = deque()
        for pending in self._pending:
            if pending.learner_start and pending.learner_start != learner_start:
                self.core.rejected["sample_superseded"] += 1
                self._reply_err(pending.query, "superseded: a new start of the learner asks now")
            else:
                kept.append(pending)
        self._pending = kept

    def _serve(self, query: zenoh.Query, size: int) -> None:
        batch = self.core.sample(size)
        self._reply(query, self.keys.replay_sample, batch.SerializeToString())
        self._update_flow()

    def _serve_pending(self) -> None:
        now = time.monotonic()
        while self._pending:
            head = self._pending[0]
            if now - head.since > PENDING_TIMEOUT_S:
                self._pending.popleft()
                self.core.limiter.stats.sample_wait_s += now - head.since
                self.core.rejected["sample_expired"] += 1
                self._reply_err(head.query, f"timeout: held {now - head.since:.0f} s by the rate limiter")
                continue
            if not self.core.can_sample():
                break
            self._pending.popleft()
            self.core.limiter.stats.sample_wait_s += now - head.since
            self._serve(head.query, head.batch_size)

    def _reply(self, query: zenoh.Query, key: str, payload: bytes) -> None:
        try:
            query.reply(key, payload)
        except zenoh.ZError as err:
            log.debug("reply on %s failed: %s", key, err)
        finally:
            query.drop()

    def _reply_err(self, query: zenoh.Query, message: str) -> None:
        try:
            query.reply_err(message)
        except zenoh.ZError as err:
            log.debug("error reply failed: %s", err)
        finally:
            query.drop()

    def _flow_message(self) -> bytes:
        return self.core.flow_control().SerializeToString()

    def _publish_flow(self) -> None:
        self._flow_pub.put(self._flow_message())
        self._last_flow = time.monotonic()

    def _update_flow(self) -> None:
        if self.core.update_pause():
            log.debug("flow: pause=%s", self.core.limiter.paused)
            self._publish_flow()

    def _tick(self) -> None:
        self._update_flow()
        now = time.monotonic()
        if now - self._last_flow >= FLOW_INTERVAL_S:
            self._publish_flow()
        if self.core.record is not None:
            self.core.record.maybe_flush()
        if now - self._last_stats_log >= STATS_LOG_INTERVAL_S:
            self._log_stats(now)

    def _log_stats(self, now: float) -> None:
        stats = self.core.stats()
        ins0, smp0, t0 = self._last_counts
        dt = max(now - t0, 1e-9)
        log.info(
            "replay: %d episodes / %d transitions stored (%d inserted, %d evicted), insert %.0f tr/s, "
            "sample %.0f tr/s, %d waiting, paused=%s, phase %s (epoch %d), %.1f bytes/transition, rejected %s, "
            "%d actors sent, %d episodes missing (gaps)",
            stats.episodes,
            stats.transitions,
            stats.inserted_episodes,
            stats.evicted_episodes,
            (stats.inserted_transitions - ins0) / dt,
            (stats.sampled_transitions - smp0) / dt,
            len(self._pending),
            stats.inserts_paused,
            phase_name(stats.phase),
            stats.phase_epoch,
            stats.bytes_per_transition,
            dict(stats.rejected) or "none",
            len(stats.actors),
            sum(a.gaps for a in stats.actors.values()),
        )
        self._last_counts = (stats.inserted_transitions, stats.sampled_transitions, now)
        self._last_stats_log = now

    def close(self) -> None:
        """Undeclare everything and answer the held queries, so the session closes at once."""
        with self._core_lock:  # a fast-path sample in flight finishes first
            self._closing.set()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclare failed: %s", err)
        with self._core_lock:
            while self._pending:
                self._reply_err(self._pending.popleft().query, "unavailable: the replay is shutting down")
            while self._queries:
                self._reply_err(self._queries.popleft().query, "unavailable: the replay is shutting down")
            while True:
                try:
                    event = self._events.get_nowait()
                except queue.Empty:
                    break
                if isinstance(event, _EpisodeIn):
                    self.core.ingest(event.key, event.payload)  # already received: keep it
                elif not isinstance(event, _Tick):
                    self._reply_err(event.query, "unavailable: the replay is shutting down")
