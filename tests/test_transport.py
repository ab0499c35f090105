"""The Zenoh session helper: loopback peers, late joiners, clear errors."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest
import zenoh
from support.processes import free_port, wait_until

from d2sr.core.config import ServiceConfig
from d2sr.core.transport import (
    LOSSLESS,
    LatestValue,
    TransportError,
    fetch_latest,
    open_session,
    query_one,
    reliable_publisher,
    zenoh_config,
)


def test_config_file_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "client.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    conf = zenoh_config(ServiceConfig(zenoh_config=path, connect=("tcp/127.0.0.1:2",), multicast=False))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(TransportError, match="bad Zenoh configuration"):
        zenoh_config(ServiceConfig(zenoh_config=bad))


def test_taken_listen_endpoint_is_a_clear_error(hub: zenoh.Session, endpoint: str) -> None:
    with pytest.raises(TransportError, match=r"cannot open the Zenoh session \(listen \['tcp/127.0.0.1"):
        open_session(ServiceConfig(listen=(endpoint,), multicast=False))


def test_reliable_put_and_latest_value_for_late_joiners(hub: zenoh.Session, peer: Callable[[], zenoh.Session]) -> None:
    got: list[bytes] = []
    other = peer()
    sub = other.declare_subscriber("t/ep", lambda s: got.append(s.payload.to_bytes()))
    pub = reliable_publisher(hub, "t/ep")
    wait_until(lambda: (pub.put(b"probe"), got)[1], 5, "subscriber to see the hub")
    for i in range(200):
        pub.put(str(i).encode())
    numbered = lambda: [g for g in got if g != b"probe"]  # noqa: E731
    wait_until(lambda: len(numbered()) == 200, 5, "all 200 reliable puts")
    assert numbered() == [str(i).encode() for i in range(200)]
    sub.undeclare()

    latest = LatestValue(hub, "t/weights")
    assert fetch_latest(other, "t/weights", timeout_s=0.5) is None
    latest.put(b"v1")
    latest.put(b"v2")
    late = peer()
    assert wait_until(lambda: fetch_latest(late, "t/weights", timeout_s=0.5), 5, "late joiner fetch") == b"v2"


def test_query_one_reports_errors_and_silence(hub: zenoh.Session, peer: Callable[[], zenoh.Session]) -> None:
    other = peer()
    q = hub.declare_queryable("t/q", lambda query: query.reply_err(b"bad_request: batch_size 0"))

    def error_reply() -> str | None:
        try:
            query_one(other, "t/q", b"", timeout_s=0.5)
        except TransportError as err:
            return None if "no answer" in str(err) else str(err)
        raise AssertionError("an error reply was taken for a success")

    assert wait_until(error_reply, 5, "the error reply") == "t/q: bad_request: batch_size 0"
    q.undeclare()
    with pytest.raises(TransportError, match=r"no answer on t/nobody within 0.3 s"):
        query_one(other, "t/nobody", timeout_s=0.3)


def test_two_peers_by_multicast_free_connect() -> None:
    port = free_port()
    a = open_session(ServiceConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast=False))
    b = open_session(ServiceConfig(connect=(f"tcp/127.0.0.1:{port}",), multicast=False))
    try:
        q = a.declare_queryable("t/echo", lambda query: query.reply("t/echo", query.payload.to_bytes()))
        assert wait_until(lambda: _try(lambda: query_one(b, "t/echo", b"hi", 0.5)), 5, "echo") == b"hi"
        q.undeclare()
    finally:
        b.close()
        a.close()


T = TypeVar("T")


def _try(fn: Callable[[], T]) -> T | None:
    try:
        return fn()
    except TransportError:
        return None


def test_lossless_settings_apply_where_the_file_keeps_zenoh_defaults(tmp_path: Path) -> None:
    conf = zenoh_config(ServiceConfig())
    for key, value in LOSSLESS.items():
        assert json.loads(conf.get_json(key)) == json.loads(value), key
    path = tmp_path / "own.json5"
    path.write_text("{ transport: { link: { tx: { lease: 20000 } } } }")
    own = zenoh_config(ServiceConfig(zenoh_config=path))
    assert json.loads(own.get_json("transport/link/tx/lease")) == 20000  # the file's own value stays
    assert json.loads(own.get_json("transport/shared_memory/enabled")) is False
    key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    assert json.loads(own.get_json(key)) == json.loads(LOSSLESS[key])


def test_a_query_nobody_can_answer_says_so_at_once(hub: zenoh.Session, peer: Callable[[], zenoh.Session]) -> None:
    import time

    start = time.monotonic()
    with pytest.raises(TransportError, match=r"no answer on t/none: the query ended after 0\.\d s without a reply"):
        query_one(peer(), "t/none", timeout_s=10.0)
    assert time.monotonic() - start < 5.0  # it did not wait the 10 s it says it did not wait
