"""deploy/: the router's user/password authentication and access control, and TLS, against a real
router process (`python -m d2sr.cli.router`) on loopback, with in-process client sessions opened
from the role configs in deploy/clients/.

Every refusal is shown next to the same operation succeeding with the right credentials, so a
test cannot pass because nothing flows at all."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from support.processes import REPO, ServiceProcess, free_port, wait_until

from d2sr.core import codec
from d2sr.core.config import ServiceConfig
from d2sr.core.keys import Keys
from d2sr.core.transport import LatestValue, TransportError, fetch_latest, open_session, query_one, reliable_publisher
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest
from d2sr.v1.replay_pb2 import ReplayStats, SetPhase

DEPLOY = REPO / "deploy"
ROLES = ("actor", "replay", "learner", "operator")
REFUSED_WAIT_S = 1.5  # how long a query the router dropped is given to be answered anyway
SETTLE_S = 0.5  # declarations reach the other clients through the router


def credentials() -> dict[str, str]:
    lines = (DEPLOY / "credentials.txt").read_text().splitlines()
    return dict(line.split(":", 1) for line in lines if line.strip())


def start_router(config: Path, endpoint: str, log_path: Path) -> ServiceProcess:
    router = ServiceProcess("d2sr.cli.router", ["--zenoh-config", str(config), "--listen", endpoint], log_path)
    router.wait_for_log("router ready", 30)
    return router


@pytest.fixture(scope="module")
def router_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The router of deploy/router.json5 (run from the repository root, as the how-to says),
    listening on a free loopback port instead of 0.0.0.0:7447."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(DEPLOY / "router.json5", endpoint, tmp_path_factory.mktemp("router") / "router.log")
    yield endpoint
    assert router.terminate() == 0, router.log()


@pytest.fixture
def client(router_endpoint: str) -> Iterator[Callable[..., zenoh.Session]]:
    """Factory: a session of `role` opened from deploy/clients/<role>.json5, connected to the router."""
    sessions: list[zenoh.Session] = []

    def make(role: str) -> zenoh.Session:
        cfg = ServiceConfig(zenoh_config=DEPLOY / "clients" / f"{role}.json5", connect=(router_endpoint,))
        session = open_session(cfg)
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


class Inbox:
    """What a subscriber received, as payloads."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.payloads.append(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self.payloads


class Server:
    """A queryable that answers `reply` and remembers how many queries reached it."""

    def __init__(self, session: zenoh.Session, key: str, reply: bytes) -> None:
        self.queries = 0
        self._queryable = session.declare_queryable(key, self._on, complete=True)
        self._key = key
        self._reply = reply

    def _on(self, query: zenoh.Query) -> None:
        self.queries += 1
        query.reply(self._key, self._reply)


def answer(session: zenoh.Session, key: str, payload: bytes | None = None, timeout_s: float = 10.0) -> bytes:
    """The reply to a query on `key`, asking again while the queryable's declaration is still on
    its way through the router (a query that finds no queryable is finished at once)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return query_one(session, key, payload, timeout_s=2.0)
        except TransportError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def deliver(publisher: zenoh.Publisher, payload: bytes, inboxes: list[Inbox], what: str) -> None:
    """Put `payload` until every inbox has it: a client publisher sends nothing before it has
    heard of a matching subscriber through the router."""

    def arrived() -> bool:
        if all(inbox.has(payload) for inbox in inboxes):
            return True
        publisher.put(payload)
        return False

    wait_until(arrived, 10, what, interval_s=0.2)


def refused(session: zenoh.Session, key: str, payload: bytes | None = None) -> bool:
    """True if a query on `key` gets no answer (the router dropped it)."""
    try:
        query_one(session, key, payload, timeout_s=REFUSED_WAIT_S)
    except TransportError as err:
        return "no answer" in str(err)
    return False


def test_role_configs_match_the_credentials_and_the_tls_router_has_the_same_acl() -> None:
    creds = credentials()
    assert set(creds) == set(ROLES)
    for role in ROLES:
        conf = zenoh.Config.from_file(str(DEPLOY / "clients" / f"{role}.json5"))
        assert json.loads(conf.get_json("mode")) == "client"
        assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == role
        assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == creds[role]
        assert "EXAMPLE" in creds[role] and "CHANGE-ME" in creds[role]  # nobody mistakes them for real ones
    plain = zenoh.Config.from_file(str(DEPLOY / "router.json5"))
    tls = zenoh.Config.from_file(str(DEPLOY / "tls" / "router-tls.json5"))
    assert json.loads(plain.get_json("access_control")) == json.loads(tls.get_json("access_control"))
    assert json.loads(plain.get_json("access_control/default_permission")) == "deny"
    client_tls = zenoh.Config.from_file(str(DEPLOY / "tls" / "client-tls.json5"))
    assert json.loads(client_tls.get_json("transport/auth/usrpwd/password")) == creds["actor"]


def test_actor_puts_episodes_reads_weights_and_serves_its_status(
    client: Callable[..., zenoh.Session], run_name: str
) -> None:
    keys = Keys(run_name)
    actor, replay, learner, operator = (client(role) for role in ROLES)
    episodes = Inbox(replay, keys.all_episodes)
    weights_inbox = Inbox(actor, keys.weights)
    latest = LatestValue(learner, keys.weights)
    Server(actor, keys.actor_status("a-0"), b"status")
    time.sleep(SETTLE_S)

    episode = Episode(actor_id="a-0", env_id="FetchReach-v4").SerializeToString()
    deliver(reliable_publisher(actor, keys.episodes("a-0")), episode, [episodes], "the actor's episode at the replay")
    wait_until(lambda: latest.put(b"weights v1") or weights_inbox.has(b"weights v1"), 10, "weights at the actor", 0.2)
    assert answer(actor, keys.weights) == b"weights v1"  # late joiners query the weights (fetch_latest)
    assert fetch_latest(actor, keys.weights) == b"weights v1"
    assert answer(operator, keys.actor_status("a-0")) == b"status"


def test_only_learner_and_operator_may_switch(client: Callable[..., zenoh.Session], run_name: str) -> None:
    keys = Keys(run_name)
    learner = client("learner")
    reply = ControlReply(ok=True, message="switched").SerializeToString()
    control = Server(learner, keys.control, reply)
    actor, operator, other_learner = client("actor"), client("operator"), client("learner")
    time.sleep(SETTLE_S)
    switch = ControlRequest(command="switch").SerializeToString()

    assert codec.parse(ControlReply, answer(operator, keys.control, switch)).ok  # the learner is there
    served = control.queries
    assert refused(actor, keys.control, switch)
    assert control.queries == served  # the router dropped it: the learner never saw it
    assert codec.parse(ControlReply, answer(other_learner, keys.control, switch)).ok
    assert control.queries == served + 1


def test_only_learner_and_operator_may_set_the_replay_phase(
    client: Callable[..., zenoh.Session], run_name: str
) -> None:
    keys = Keys(run_name)
    replay = client("replay")
    phase = Server(replay, keys.replay_phase, ReplayStats(phase_epoch=1).SerializeToString())
    stats = Server(replay, keys.replay_stats, ReplayStats().SerializeToString())
    sample = Server(replay, keys.replay_sample, b"batch")
    actor, learner, operator = client("actor"), client("learner"), client("operator")
    time.sleep(SETTLE_S)
    set_phase = SetPhase(recompute=True).SerializeToString()

    assert codec.parse(ReplayStats, answer(learner, keys.replay_phase, set_phase)).phase_epoch == 1
    assert answer(learner, keys.replay_sample) == b"batch"
    served = (phase.queries, sample.queries)
    assert refused(actor, keys.replay_phase, set_phase)
    assert refused(actor, keys.replay_sample)  # actors do not read the buffer either
    assert (phase.queries, sample.queries) == served  # neither reached the replay
    assert codec.parse(ReplayStats, answer(operator, keys.replay_phase, set_phase)).phase_epoch == 1
    assert answer(learner, keys.replay_stats) is not None and stats.queries >= 1
    assert phase.queries == served[0] + 1


def test_error_replies_reach_the_learner(client: Callable[..., zenoh.Session], run_name: str) -> None:
    """The replay answers invalid sample requests with `reply_err("<reason>: ...")`; through the
    router the learner gets that reason, not a time-out."""
    keys = Keys(run_name)
    replay, learner = client("replay"), client("learner")

    def on_sample(query: zenoh.Query) -> None:
        query.reply_err(b"bad_request: batch_size 0")

    queryable = replay.declare_queryable(keys.replay_sample, on_sample, complete=True)

    def reason() -> str | None:
        try:
            query_one(learner, keys.replay_sample, b"\x00", timeout_s=2.0)
        except TransportError as err:
            return str(err) if "bad_request" in str(err) else None
        return None

    assert "bad_request: batch_size 0" in str(wait_until(reason, 10, "the replay's error reply"))
    queryable.undeclare()


def test_actor_cannot_publish_or_serve_weights_nor_pause_the_actors(
    client: Callable[..., zenoh.Session], run_name: str
) -> None:
    keys = Keys(run_name)
    actor, other_actor, operator, learner, replay = (
        client(r) for r in ("actor", "actor", "operator", "learner", "replay")
    )
    at_actor, at_operator = Inbox(other_actor, keys.weights), Inbox(operator, keys.weights)
    flow_at_actor = Inbox(other_actor, keys.replay_flow)
    fake_server = Server(actor, keys.weights, b"fake weights")  # an actor posing as the learner
    weights, flow = reliable_publisher(learner, keys.weights), reliable_publisher(replay, keys.replay_flow)
    # The subscribers are reachable: the right roles' puts arrive.
    deliver(weights, b"real weights", [at_actor, at_operator], "the learner's weights")
    deliver(flow, b"real flow", [flow_at_actor], "the replay's flow signal")

    fake_weights, fake_flow = reliable_publisher(actor, keys.weights), reliable_publisher(actor, keys.replay_flow)
    for _ in range(5):
        fake_weights.put(b"fake weights")
        fake_flow.put(b"fake pause")
        time.sleep(0.1)
    assert fetch_latest(other_actor, keys.weights, timeout_s=REFUSED_WAIT_S) is None
    assert fake_server.queries == 0
    # Sent after the fakes: once these arrived, the fakes would have too.
    deliver(weights, b"real weights 2", [at_actor, at_operator], "the learner's second weights")
    deliver(flow, b"real flow 2", [flow_at_actor], "the replay's second flow signal")
    time.sleep(0.3)
    assert not at_actor.has(b"fake weights") and not at_operator.has(b"fake weights")
    assert not flow_at_actor.has(b"fake pause")


def test_actor_cannot_pose_as_replay_or_learner_in_liveliness(
    client: Callable[..., zenoh.Session], run_name: str
) -> None:
    keys = Keys(run_name)
    actor, operator = client("actor"), client("operator")
    tokens = [actor.liveliness().declare_token(keys.alive(role, "x")) for role in ("actor", "replay", "learner")]
    seen = wait_until(
        lambda: {
            keys.parse_alive(str(r.ok.key_expr)) for r in operator.liveliness().get(keys.all_alive, timeout=1.0) if r.ok
        },
        5,
        "the actor's own liveliness token",
    )
    time.sleep(SETTLE_S)
    seen |= {
        keys.parse_alive(str(r.ok.key_expr)) for r in operator.liveliness().get(keys.all_alive, timeout=1.0) if r.ok
    }
    assert seen == {("actor", "x")}
    del tokens


@pytest.mark.parametrize(
    ("user", "password"),
    [("actor", "not-the-password"), ("nobody", "EXAMPLE-actor-password-CHANGE-ME"), (None, None)],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_clients_without_valid_credentials_cannot_connect(
    router_endpoint: str, user: str | None, password: str | None
) -> None:
    conf = zenoh.Config.from_file(str(DEPLOY / "clients" / "actor.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([router_endpoint]))
    if user is None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({}))
    else:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(conf).close()


@pytest.mark.parametrize(
    "command", [["d2sr.replay.main", "--run", "x"], ["d2sr.cli.main", "status"]], ids=["replay", "d2sr-status"]
)
def test_a_process_with_a_wrong_password_exits_with_a_clear_error(
    router_endpoint: str, tmp_path: Path, command: list[str]
) -> None:
    bad = tmp_path / "replay-bad.json5"
    text = (DEPLOY / "clients" / "replay.json5").read_text()
    bad.write_text(re.sub(r'password: "[^"]*"', 'password: "wrong"', text))
    proc = subprocess.run(
        [sys.executable, "-m", *command, "--zenoh-config", str(bad), "--connect", router_endpoint],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Unable to connect" in proc.stdout + proc.stderr, proc.stdout + proc.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not found: deploy/tls/make-certs.sh needs it")
def test_tls_router_with_generated_certificates(tmp_path: Path, run_name: str) -> None:
    certs = tmp_path / "certs"
    subprocess.run([str(DEPLOY / "tls" / "make-certs.sh"), str(certs)], check=True, capture_output=True, cwd=REPO)
    other_ca = tmp_path / "other"
    subprocess.run([str(DEPLOY / "tls" / "make-certs.sh"), str(other_ca)], check=True, capture_output=True, cwd=REPO)
    # The shipped TLS config, pointed at this test's certificates.
    config = tmp_path / "router-tls.json5"
    config.write_text((DEPLOY / "tls" / "router-tls.json5").read_text().replace("deploy/tls/certs", str(certs)))
    port = free_port()
    router = start_router(config, f"tls/127.0.0.1:{port}", tmp_path / "router.log")
    try:
        creds = credentials()

        def tls_client(role: str, ca: Path, host: str = "127.0.0.1") -> zenoh.Session:
            conf = zenoh.Config.from_file(str(DEPLOY / "tls" / "client-tls.json5"))
            conf.insert_json5("connect/endpoints", json.dumps([f"tls/{host}:{port}"]))
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca / "ca.pem")))
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(role))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(creds[role]))
            return zenoh.open(conf)

        keys = Keys(run_name)
        sessions = {
            role: tls_client(role, certs, host="localhost" if role == "replay" else "127.0.0.1") for role in ROLES
        }
        try:
            inbox = Inbox(sessions["replay"], keys.all_episodes)
            control = Server(sessions["learner"], keys.control, b"ack")
            deliver(reliable_publisher(sessions["actor"], keys.episodes("a-0")), b"over tls", [inbox], "TLS episode")
            # The access control holds over TLS too.
            assert answer(sessions["operator"], keys.control) == b"ack"
            assert refused(sessions["actor"], keys.control) and control.queries == 1
        finally:
            for session in sessions.values():
                session.close()
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            tls_client("actor", other_ca).close()  # a router certificate of another CA is not trusted
        plain = zenoh.Config.from_file(str(DEPLOY / "clients" / "actor.json5"))
        plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(plain).close()  # no plain TCP on the TLS port
    finally:
        assert router.terminate() == 0, router.log()
