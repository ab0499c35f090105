"""Shared test fixtures: real Zenoh sessions on loopback (multicast scouting off) and real
service processes.

Topology: the test process opens a hub session listening on a free loopback port; every
other session (in-process or a service process) connects to it, and Zenoh's gossip lets
them reach each other directly.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
import zenoh
from support.processes import ServiceProcess, free_port, stop_all

from d2sr.core.config import ServiceConfig
from d2sr.core.shutdown import PARENT_ENV
from d2sr.core.transport import open_session

# The tests' own torch work is tiny: a second intra-op thread only spins against the service
# processes and whatever else runs on a small machine (400 Adam steps of a 32-unit net: 0.5 s
# on one thread, 30 s on two on a busy 2-core machine). Service processes choose their own.
torch.set_num_threads(1)

# Every process a test starts watches this one (`stop_with_parent`): should pytest die (kill -9,
# a CI timeout) its services, trainings and experiments stop instead of training on as orphans
# beside the next run. Processes are started from pytest's main thread only: PR_SET_PDEATHSIG
# fires when the thread that started a child ends, not the process.
os.environ[PARENT_ENV] = str(os.getpid())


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
    session = open_session(ServiceConfig(listen=(endpoint,), multicast=False))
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
        session = open_session(ServiceConfig(connect=(endpoint,), multicast=False))
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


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
    stop_all(started)
