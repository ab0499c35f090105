"""Talking to running services over Zenoh: their stats, control and status queryables, waiting
until a queryable is routed, and publishing from a separate process."""

from __future__ import annotations

import pickle
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from d2sr.core import codec
from d2sr.core.keys import Keys
from d2sr.core.transport import query_one
from d2sr.v1.learner_pb2 import ActorStatus, ControlReply, ControlRequest
from d2sr.v1.replay_pb2 import ReplayStats
from support.processes import REPO, wait_until

# -- queries to running services -----------------------------------------------------------


def replay_stats(session: zenoh.Session, run: str, timeout_s: float = 10.0) -> ReplayStats:
    return codec.parse(ReplayStats, query_one(session, Keys(run).replay_stats, timeout_s=timeout_s))


def control(session: zenoh.Session, run: str, command: str | bytes, timeout_s: float = 30.0) -> ControlReply:
    """The learner's reply to a command, or to raw bytes (hostile input) sent as they are."""
    payload = command if isinstance(command, bytes) else ControlRequest(command=command).SerializeToString()
    return codec.parse(ControlReply, query_one(session, Keys(run).control, payload, timeout_s=timeout_s))


def actor_status(session: zenoh.Session, run: str, actor_id: str, timeout_s: float = 10.0) -> ActorStatus:
    return codec.parse(ActorStatus, query_one(session, Keys(run).actor_status(actor_id), timeout_s=timeout_s))


_PUBLISHER = r"""
import pickle, sys, time
import zenoh
from d2sr.core.config import ServiceConfig
from d2sr.core.transport import open_session, reliable_publisher

job = pickle.loads(open(sys.argv[1], "rb").read())
session = open_session(ServiceConfig(connect=(job["endpoint"],), multicast=False))
publishers = {}
for key, _ in job["items"]:
    if key not in publishers:
        publishers[key] = reliable_publisher(session, key)
deadline = time.monotonic() + 20
for pub in publishers.values():
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
for key, payload in job["items"]:
    publishers[key].put(payload)
time.sleep(0.5)
for pub in publishers.values():
    pub.undeclare()
session.close()
print("published", len(job["items"]))
"""


def publish_from_process(tmp_path: Path, endpoint: str, items: list[tuple[str, bytes]]) -> None:
    """Publish (key, payload) items from a separate process, reliably, once subscribers match."""
    job = tmp_path / f"job-{time.monotonic_ns()}.pkl"
    job.write_bytes(pickle.dumps({"endpoint": endpoint, "items": items}))
    out = subprocess.run(
        [sys.executable, "-c", _PUBLISHER, str(job)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "published" in out.stdout, out.stderr


def wait_for_queryable(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> None:
    """Wait until `session` routes a query on `key` to some queryable.

    A service declares its queryables and then logs that it is ready, but the declaration reaches
    another session (the tests' hub) a moment later, under load much later. A query sent before it
    arrives matches nothing and ends at once without a reply, which `query_one` reports as "no
    answer within N s" although nobody waited: wait for the route before the first query."""
    querier = session.declare_querier(key)
    try:
        wait_until(lambda: querier.matching_status.matching, timeout_s, f"a queryable on {key}", interval_s=0.01)
    finally:
        querier.undeclare()
