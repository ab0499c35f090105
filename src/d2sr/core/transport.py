"""Zenoh sessions and the publishing patterns the services share.

One session per process, opened after the process starts (Zenoh runs its own threads).
Peer mode with Zenoh's default discovery is the embedded default on one machine; across
machines a session connects to routers (`--connect`, or a JSON5 `--zenoh-config`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable

import zenoh

from d2sr.core.config import TransportSettings
from d2sr.core.keys import Keys

log = logging.getLogger(__name__)

LOCAL_HUB = "tcp/127.0.0.1:7447"
"""Where `d2sr train` listens by default, and where operator commands look first."""


class TransportError(RuntimeError):
    pass


LOSSLESS: dict[str, str] = {
    # Shared memory lost whole batches of episodes (12-34 in a row, silently) on a starved CPU.
    "transport/shared_memory/enabled": "false",
    # A BLOCK put to a slow subscriber must wait, not close the transport after Zenoh's 5 s
    # (closing drops everything in flight); keep-alives can then also be late: a longer lease.
    "transport/link/tx/queue/congestion_control/block/wait_before_close": "3600000000",
    "transport/link/tx/lease": "60000",
}
"""Settings under which no episode is lost under load (docs/reliability.md, tests/test_load.py).
Applied to every session wherever its JSON5 file leaves Zenoh's default value in place (a file
that spells out Zenoh's default gets d2sr's value too)."""


def zenoh_config(cfg: TransportSettings) -> zenoh.Config:
    """The Zenoh config of a service: its JSON5 file, d2sr's lossless settings where the file
    keeps Zenoh's defaults, then the command-line overrides."""
    try:
        conf = zenoh.Config.from_file(str(cfg.zenoh_config)) if cfg.zenoh_config else zenoh.Config()
        defaults = zenoh.Config()
        for key, value in LOSSLESS.items():
            if conf.get_json(key) == defaults.get_json(key):
                conf.insert_json5(key, value)
        if cfg.mode is not None:
            conf.insert_json5("mode", json.dumps(cfg.mode))
        if cfg.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        if cfg.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        if not cfg.multicast:
            conf.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as err:
        raise TransportError(f"bad Zenoh configuration: {err}") from None
    return conf


def open_session(cfg: TransportSettings) -> zenoh.Session:
    """Open the process's Zenoh session, or raise TransportError with the reason (for
    example a listen endpoint already in use)."""
    conf = zenoh_config(cfg)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as err:
        where = f" (listen {list(cfg.listen)})" if cfg.listen else ""
        raise TransportError(f"cannot open the Zenoh session{where}: {err}") from None
    log.debug("zenoh session %s open", session.zid())
    return session


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that never drops: blocking congestion control, reliable delivery.

    Under Zenoh's default congestion control (DROP) messages are lost when a subscriber
    falls behind; episodes and weights must not be.
    """
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )


class LatestValue:
    """Publishes a value on `key` and serves the newest one to late joiners by a queryable
    on the same key, so a restarted subscriber gets it at once (`fetch_latest`)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._key = key
        self._lock = threading.Lock()
        self._latest: bytes | None = None
        self._publisher = reliable_publisher(session, key)
        self._queryable = session.declare_queryable(key, self._serve, complete=True)

    def _serve(self, query: zenoh.Query) -> None:
        with self._lock:
            latest = self._latest
        if latest is not None:
            query.reply(self._key, latest)

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._latest = payload
        self._publisher.put(payload)

    def undeclare(self) -> None:
        self._queryable.undeclare()
        self._publisher.undeclare()


def fetch_latest(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> bytes | None:
    """The newest value a LatestValue serves on `key`, or None if nobody answers in time."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


def query_one(session: zenoh.Session, key: str, payload: bytes | None = None, timeout_s: float = 5.0) -> bytes:
    """Send one query and return the first successful reply's payload.

    Raises TransportError with the error reply's text, or when nobody answers in time.
    """
    errors: list[str] = []
    start = time.monotonic()
    for reply in session.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        errors.append(reply.err.payload.to_string())
    if errors:
        raise TransportError(f"{key}: {errors[0]}")
    waited = time.monotonic() - start
    if waited < timeout_s - 0.5:
        # A query that no queryable matches ends at once, without a reply: not a slow service.
        raise TransportError(
            f"no answer on {key}: the query ended after {waited:.1f} s without a reply, so no service "
            "answering it is reachable (yet), or none runs on this run"
        )
    raise TransportError(f"no answer on {key} within {timeout_s:g} s (is the service running on this run?)")


def alive(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[str]:
    """Key expressions of the liveliness tokens matching `key` now."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]


def subscribe(session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
    """A subscriber whose callback errors are logged, never raised into Zenoh's threads."""

    def guarded(sample: zenoh.Sample) -> None:
        try:
            callback(sample)
        except Exception:
            log.exception("handler for %s failed", sample.key_expr)

    return session.declare_subscriber(key, guarded)


DUPLICATE_SETTLE_S = 2.0
"""How long a starting learner or replay watches for another one of its run before it goes on:
peers meet one by one (gossip), so a token already on the bus may take a moment to show."""


def process_ident(base: str | None = None) -> str:
    """A liveliness id that names the process, `[<base>-]<host>-pid<pid>`, so a refusal can say
    which process holds the run."""
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname()) or "host"
    return f"{base + '-' if base else ''}{host}-pid{os.getpid()}"


class DuplicateServiceWatch:
    """The other live services of one role on a run, watched from before this one declares its
    own token (a liveliness subscriber with history, so tokens already there count).

    A run has one learner and one replay: a second one (a resume beside an orphan, a second
    `d2sr-learner --run R`) would train it twice. The starting service refuses; one already
    running is left alone, whatever starts beside it."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str) -> None:
        self._keys = keys
        self._role = role
        self._lock = threading.Lock()
        self._seen: set[str] = set()
        self._since = time.monotonic()
        self._subscriber = session.liveliness().declare_subscriber(
            f"{keys.root}/alive/{role}/*", self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = self._keys.parse_alive(str(sample.key_expr))
        if parsed is None or parsed[0] != self._role:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._seen.add(parsed[1])
            else:
                self._seen.discard(parsed[1])

    def wait(self, settle_s: float = DUPLICATE_SETTLE_S, stop: threading.Event | None = None) -> list[str]:
        """Ids of the others alive once `settle_s` has passed since the watch began (a token
        that goes within it, e.g. a replay just killed before its restart, does not count)."""
        remaining = settle_s - (time.monotonic() - self._since)
        if remaining > 0:
            if stop is not None:
                stop.wait(remaining)
            else:
                time.sleep(remaining)
        with self._lock:
            return sorted(self._seen)

    def refusal(self, run: str, others: list[str]) -> str:
        return (
            f"another {self._role} of run {run!r} is alive ({', '.join(others)}); refusing to start a second one. "
            f"Stop that process first, or pick another --run"
        )

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._subscriber.undeclare()
