"""The learner's control queryable (d2sr/<run>/control): `switch` and `status` requests.

A request is parsed on the Zenoh thread and queued (or refused at once if unparsable); the
training thread answers it between two updates, so a switch never races an update. During
an epoch's evaluation only status requests are answered; a switch waits for the evaluation
to end.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable

import zenoh

from d2sr.core import codec
from d2sr.core import run_dir as run_files
from d2sr.core.config import LearnerConfig
from d2sr.core.methods import method
from d2sr.core.python_logging import RateLimitedLogger
from d2sr.learner.progress import Progress
from d2sr.learner.switch import SwitchResult, refusal
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest, LearnerMetrics

log = logging.getLogger("d2sr.learner")

MAX_CONTROL_BYTES = 4096


class Control:
    """The queue of operator requests and their answers."""

    def __init__(self, key: str, cfg: LearnerConfig) -> None:
        self.key = key
        self.cfg = cfg
        self.method = method(cfg.rewards.method)
        self.rejected = 0
        """Requests refused unread (unparsable or oversized)."""
        self.last_epoch: LearnerMetrics | None = None
        """The last epoch's row as published, for status replies (set by the learner)."""
        self._queue: queue.Queue[tuple[zenoh.Query, ControlRequest]] = queue.Queue()
        self._rlog = RateLimitedLogger(log)

    def on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: parse and queue; the training thread answers."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = codec.parse(ControlRequest, payload, max_bytes=MAX_CONTROL_BYTES)
        except codec.CodecError as err:
            self.rejected += 1
            self._rlog.warning(err.reason, "rejected a control request: %s", err)
            query.reply(self.key, ControlReply(ok=False, message=f"{err.reason}: {err}").SerializeToString())
            return
        self._queue.put((query, request))

    def serve(
        self,
        progress: Progress,
        switch: Callable[[], SwitchResult],
        status: Callable[[], str],
        *,
        allow_switch: bool,
    ) -> None:
        """Training thread: answer every queued request; `switch` does the switch, `status`
        gives the status line. Without `allow_switch` switch requests stay queued."""
        deferred: list[tuple[zenoh.Query, ControlRequest]] = []
        while True:
            try:
                query, request = self._queue.get_nowait()
            except queue.Empty:
                break
            if request.command == "switch" and not allow_switch:
                deferred.append((query, request))  # after the evaluation in progress
                continue
            reply = self._answer(request, progress, switch, status)
            query.reply(self.key, reply.SerializeToString())
            del query  # dropping the query finalises it for the asker
        for item in deferred:
            self._queue.put(item)

    def refuse_pending(self, progress: Progress, why: str) -> None:
        """Answer every queued request with a refusal saying `why` (the learner is stopping)."""
        while True:
            try:
                query, _ = self._queue.get_nowait()
            except queue.Empty:
                return
            query.reply(self.key, self._reply(progress, False, why, reset_done=False).SerializeToString())

    def _answer(
        self, request: ControlRequest, progress: Progress, switch: Callable[[], SwitchResult], status: Callable[[], str]
    ) -> ControlReply:
        if request.command == "status":
            return self._reply(progress, True, status())
        if request.command == "switch":
            reason = refusal(self.method, progress)
            if reason is not None:
                return self._reply(progress, False, reason, reset_done=False)
            log.info("switch requested by an operator")
            result = switch()
            return self._reply(progress, result.ok, result.message, reset_done=result.reset_done)
        return self._reply(progress, False, f"unknown command {request.command!r}; use 'switch' or 'status'")

    def _reply(self, progress: Progress, ok: bool, message: str, reset_done: bool | None = None) -> ControlReply:
        """A ControlReply with the learner's state and its last epoch's row; `reset_done` defaults
        to whether a reset happened."""
        p = progress
        reply = ControlReply(
            ok=ok,
            message=message,
            phase=p.phase,  # type: ignore[arg-type]
            env_steps=p.env_steps,
            updates=p.updates,
            reset_done=(p.resets > 0) if reset_done is None else reset_done,
            epoch=p.epoch,
            test_success=p.last_test_success,
            weights_version=p.weights_version,
            method=self.cfg.rewards.method,
            env_id=self.cfg.env,
            switched=p.switched,
            service_restarts=len(run_files.service_restarts(self.cfg.run_dir)),
        )
        if self.last_epoch is not None:
            reply.last_epoch.CopyFrom(self.last_epoch)
        return reply
