"""Epoch-end evaluation (docs/design.md §5, §7): ask the alive actor workers for deterministic
test episodes and aggregate their EvalResults, weighted by episodes."""

from __future__ import annotations

import logging
import math
import queue
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from d2sr.core import codec
from d2sr.core.keys import Keys
from d2sr.core.python_logging import RateLimitedLogger
from d2sr.core.transport import reliable_publisher, subscribe
from d2sr.v1.learner_pb2 import EvalRequest, EvalResult

log = logging.getLogger(__name__)

MAX_RESULT_BYTES = 64 * 1024


@dataclass(frozen=True)
class EvalOutcome:
    success_rate: float
    """Weighted by episodes; NaN when no result came back."""
    final_distance: float
    episodes: int
    actors: int
    """Actors asked."""


def split_episodes(total: int, workers: int) -> list[int]:
    """`total` episodes spread over `workers` as evenly as possible (the first ones get the rest)."""
    if workers <= 0:
        return []
    base, rest = divmod(total, workers)
    return [base + (1 if i < rest else 0) for i in range(workers)]


def aggregate(results: list[EvalResult]) -> tuple[float, float, int]:
    """(success rate, mean final distance, episodes) weighted by each result's episodes."""
    n = sum(r.episodes for r in results)
    if n == 0:
        return math.nan, math.nan, 0
    success = sum(r.success_rate * r.episodes for r in results) / n
    distance = sum(r.mean_final_distance * r.episodes for r in results) / n
    return success, distance, n


class Evaluator:
    def __init__(self, session: zenoh.Session, keys: Keys, timeout_s: float) -> None:
        self._session = session
        self._keys = keys
        self._timeout_s = timeout_s
        self._results: queue.Queue[EvalResult] = queue.Queue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._rlog = RateLimitedLogger(log)
        self.rejected = 0
        self._subscriber = subscribe(session, keys.eval, self._on_result)

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            result = codec.parse(EvalResult, sample.payload.to_bytes(), max_bytes=MAX_RESULT_BYTES)
        except codec.CodecError as err:
            self.rejected += 1
            self._rlog.warning(err.reason, "rejected an EvalResult on %s: %s", sample.key_expr, err)
            return
        self._results.put(result)

    def alive_actors(self) -> list[str]:
        actors: set[str] = set()
        for reply in self._session.liveliness().get(self._keys.all_alive, timeout=1.0):
            if reply.ok is not None:
                parsed = self._keys.parse_alive(str(reply.ok.key_expr))
                if parsed is not None and parsed[0] == "actor":
                    actors.add(parsed[1])
        return sorted(actors)

    def evaluate(
        self, epoch: int, weights_version: int, episodes: int, idle: Callable[[], None], stop: Callable[[], bool]
    ) -> EvalOutcome:
        """Ask the alive actors for `episodes` test episodes and wait for their results (at most
        the timeout). `idle` runs while waiting (it serves status requests)."""
        if episodes <= 0:
            return EvalOutcome(math.nan, math.nan, 0, 0)
        actors = self.alive_actors()
        if not actors:
            log.warning("epoch %d: no actor alive to run test episodes; test success recorded as NaN", epoch)
            return EvalOutcome(math.nan, math.nan, 0, 0)
        request_id = secrets.randbits(63)  # not from the seeded RNGs, so evaluation leaves them alone
        expected: dict[str, int] = {}
        for actor_id, n in zip(actors, split_episodes(episodes, len(actors)), strict=True):
            if n == 0:
                continue
            request = EvalRequest(request_id=request_id, weights_version=weights_version, episodes=n, epoch=epoch)
            publisher = self._publishers.get(actor_id)
            if publisher is None:
                publisher = self._publishers[actor_id] = reliable_publisher(
                    self._session, self._keys.evaluate(actor_id)
                )
            publisher.put(request.SerializeToString())
            expected[actor_id] = n
        results: dict[str, EvalResult] = {}
        deadline = time.monotonic() + self._timeout_s
        while len(results) < len(expected) and time.monotonic() < deadline and not stop():
            idle()
            try:
                result = self._results.get(timeout=0.05)
            except queue.Empty:
                continue
            if result.request_id != request_id or result.actor_id not in expected:
                continue  # a late answer to an earlier request
            results[result.actor_id] = result
        if len(results) < len(expected):
            missing = sorted(set(expected) - set(results))
            log.warning(
                "epoch %d: no test results from %s within %.0f s%s",
                epoch,
                missing,
                self._timeout_s,
                "" if results else "; test success recorded as NaN",
            )
        success, distance, n = aggregate(list(results.values()))
        return EvalOutcome(success, distance, n, len(expected))

    def close(self) -> None:
        self._subscriber.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
