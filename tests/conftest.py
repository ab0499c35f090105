"""Shared test fixtures: real Zenoh sessions on loopback (multicast scouting off) and real
service processes.

Topology: the test process opens a hub session listening on a free loopback port; every
other session (in-process or a service process) connects to it, and Zenoh's gossip lets
them reach each other directly.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
import zenoh

from d2sr.core.config import ServiceConfig
from d2sr.core.transport import open_session

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def run_name() -> str:
    """A run name no other test uses, so tests never see each other's traffic."""
    return f"t{uuid.uuid4().hex[:10]}"


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def hub(endpoint: str) -> Iterator[zenoh.Session]:
    """The test's own Zenoh session, listening on `endpoint`."""
    session = open_session(ServiceConfig(listen=(endpoint,), no_multicast=True))
    yield session
    session.close()


@pytest.fixture
def connect_args(endpoint: str, hub: zenoh.Session) -> list[str]:
    """Command-line flags that make a service join the hub on loopback."""
    return ["--connect", endpoint, "--no-multicast"]


@pytest.fixture
def peer(endpoint: str, hub: zenoh.Session) -> Callable[[], zenoh.Session]:
    """Factory of extra in-process sessions connected to the hub (closed after the test)."""
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        session = open_session(ServiceConfig(connect=(endpoint,), no_multicast=True))
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


class ServiceProcess:
    """A service run as a real process (`python -m MODULE ARGS`), output kept in a log file."""

    def __init__(self, module: str, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.module = module
        self.args = list(args)
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the process
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *self.args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=full_env,
            cwd=REPO,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for_log(self, text: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if not self.alive():
                raise AssertionError(f"{self.module} exited ({self.proc.returncode}) before logging {text!r}:\n{self.log()}")
            time.sleep(0.1)
        raise AssertionError(f"{self.module} did not log {text!r} within {timeout_s} s:\n{self.log()}")

    def terminate(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, then wait; SIGKILL the whole process group if it does not stop in time."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            raise AssertionError(f"{self.module} ignored SIGTERM for {timeout_s} s:\n{self.log()}") from None
        finally:
            self._log.close()

    def kill(self) -> None:
        """kill -9 of the process (not its children)."""
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Callable[..., ServiceProcess]]:
    """Factory: start a service process; every one still running is stopped after the test."""
    started: list[ServiceProcess] = []

    def start(module: str, *args: str, env: dict[str, str] | None = None) -> ServiceProcess:
        name = module.rsplit(".", 2)[-2] if module.endswith(".main") else module.rsplit(".", 1)[-1]
        proc = ServiceProcess(module, args, tmp_path / f"{name}-{len(started)}.log", env)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.alive():
            proc.proc.send_signal(signal.SIGTERM)
    for proc in started:
        try:
            proc.proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.proc.pid, signal.SIGKILL)
            proc.proc.wait()
        try:
            os.killpg(proc.proc.pid, signal.SIGKILL)  # leftovers of the group, if any
        except ProcessLookupError:
            pass


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.05) -> object:
    """Poll `predicate` until it returns something truthy; fail naming `what` on time-out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
