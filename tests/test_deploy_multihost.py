"""deploy/README.md's multi-host layout, on one machine: four network namespaces stand for the
hosts (router on A, replay + learner on B, actors on C and D), joined by a bridge in a fifth
namespace on a private subnet that exists only inside these namespaces (no route leaves them).
Every service runs from its deploy/clients/<role>.json5 and reaches the others only through the
router with its access control. Shown: training progresses through the router (the replay's
inserted episodes grow, learner metrics with test episodes from both actor hosts arrive), a
`d2sr switch` with actor credentials is refused, the same with operator credentials is
acknowledged. Needs root and `ip netns`; skipped with the reason otherwise."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest
from support.processes import REPO, ServiceProcess, wait_until

pytestmark = pytest.mark.slow

SUBNET = "10.199.0"
HOSTS = {"a": f"{SUBNET}.1", "b": f"{SUBNET}.2", "c": f"{SUBNET}.3", "d": f"{SUBNET}.4"}
ROUTER = f"tcp/{HOSTS['a']}:7447"
ENV = "FetchReach-v4"
CLIENTS = REPO / "deploy" / "clients"
# One core-light thread per process: 2 CPUs host the whole "cluster".
PROC_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def netns_unavailable() -> str | None:
    """Why this test cannot run here, or None."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns)"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` command"
    probe = f"d2srprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """Namespaces `<prefix>a..d`, each with eth0 on SUBNET, all plugged into a bridge in `<prefix>sw`."""

    def __init__(self) -> None:
        self.prefix = f"d2sr{os.getpid() % 100000}"
        self.names = {h: f"{self.prefix}{h}" for h in (*HOSTS, "sw")}
        self.made: list[str] = []

    def ns(self, host: str) -> str:
        return self.names[host]

    def up(self) -> None:
        sw = self.ns("sw")
        for name in self.names.values():
            _ip("netns", "del", name, check=False)  # leftovers of an aborted run with this pid
            _ip("netns", "add", name)
            self.made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for host, address in HOSTS.items():
            ns = self.ns(host)
            _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"to-{host}", "netns", sw)
            _ip("-n", sw, "link", "set", f"to-{host}", "master", "br0")
            _ip("-n", sw, "link", "set", f"to-{host}", "up")
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def down(self) -> None:
        for name in reversed(self.made):
            _ip("netns", "del", name, check=False)
        self.made.clear()

    def run(self, host: str, argv: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["ip", "netns", "exec", self.ns(host), *argv],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=REPO,
            env={**os.environ, **PROC_ENV},
        )


class NetnsService(ServiceProcess):
    """A ServiceProcess run inside a network namespace (`ip netns exec` execs it: same pid)."""

    def __init__(self, ns: str, module: str, args: Sequence[str], log_path: Path) -> None:
        self.module = module
        self.args = list(args)
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", module, *self.args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **PROC_ENV},
            cwd=REPO,
            start_new_session=True,
        )


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(reason)
    net = Hosts()
    try:
        net.up()
        yield net
    finally:
        net.down()


# Runs on host D with operator credentials: follows the run through the router and prints one
# JSON line per observation (replay stats, learner metrics) until it has seen `epochs` epochs.
PROBE = r"""
import json, math, sys, time, zenoh
from d2sr.core import codec
from d2sr.core.config import ServiceConfig
from d2sr.core.keys import Keys
from d2sr.core.transport import open_session, query_one
from d2sr.v1.learner_pb2 import LearnerMetrics
from d2sr.v1.replay_pb2 import ReplayStats

config, router, run, epochs, deadline_s = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5])
keys = Keys(run)
session = open_session(ServiceConfig(zenoh_config=config, connect=(router,)))
metrics = []
session.declare_subscriber(keys.metrics, lambda s: metrics.append(codec.parse(LearnerMetrics, s.payload.to_bytes())))
def stats():
    s = codec.parse(ReplayStats, query_one(session, keys.replay_stats, timeout_s=5))
    print(json.dumps({"stats": {"inserted_episodes": s.inserted_episodes, "phase": s.phase}}), flush=True)
stats()
deadline = time.monotonic() + deadline_s
while time.monotonic() < deadline and sum(1 for m in metrics if math.isfinite(m.test_success)) < epochs:
    time.sleep(0.5)
for m in list(metrics):
    print(json.dumps({"metrics": {"epoch": m.epoch, "env_steps": m.env_steps, "test_success": m.test_success,
                                  "updates": m.updates}}), flush=True)
stats()
session.close()
"""


def test_router_replay_learner_and_actors_on_separate_hosts(hosts: Hosts, tmp_path: Path, run_name: str) -> None:
    started: list[NetnsService] = []

    def start(host: str, module: str, *args: str) -> NetnsService:
        proc = NetnsService(hosts.ns(host), module, args, tmp_path / f"{host}-{module.split('.')[1]}.log")
        started.append(proc)
        return proc

    def client(role: str) -> list[str]:
        return ["--zenoh-config", str(CLIENTS / f"{role}.json5"), "--connect", ROUTER]

    try:
        ping = hosts.run("c", ["ping", "-c", "1", "-W", "2", HOSTS["a"]], 10) if shutil.which("ping") else None
        assert ping is None or ping.returncode == 0, f"host C cannot reach host A: {ping.stdout}{ping.stderr}"

        router = start("a", "d2sr.cli.router", "--zenoh-config", "deploy/router.json5", "--listen", ROUTER)
        router.wait_for_log("router ready", 30)
        run = ["--run", run_name, "--env", ENV]
        replay = start(
            "b",
            "d2sr.replay.main",
            *run,
            "--min-size-to-sample",
            "200",
            "--updates-per-episode",
            "39",
            *client("replay"),
        )
        learner = start(
            "b",
            "d2sr.learner.main",
            *run,
            "--profile",
            "cpu",
            "--hidden-sizes",
            "32",
            "32",
            "--batch-size",
            "64",
            "--episodes-per-epoch",
            "4",
            "--eval-episodes",
            "2",
            "--epochs",
            "1000",
            "--switch-epoch",
            "0",
            "--out-dir",
            str(tmp_path / "learner-run"),
            *client("learner"),
        )
        actors = [
            start(host, "d2sr.actor.main", *run, "--n", "1", "--id-prefix", f"host{host}", *client("actor"))
            for host in ("c", "d")
        ]
        replay.wait_for_log("replay ready", 60)
        learner.wait_for_log("learner ready", 90)
        for actor in actors:
            actor.wait_for_log("actor ready", 60)

        # Training goes on through the router: inserted episodes grow, epochs end with test episodes.
        probe = hosts.run(
            "d", [sys.executable, "-c", PROBE, str(CLIENTS / "operator.json5"), ROUTER, run_name, "2", "90"], 120
        )
        assert probe.returncode == 0, probe.stderr
        lines = [json.loads(line) for line in probe.stdout.splitlines() if line.startswith("{")]
        stats = [line["stats"] for line in lines if "stats" in line]
        metrics = [line["metrics"] for line in lines if "metrics" in line]
        assert stats[-1]["inserted_episodes"] > stats[0]["inserted_episodes"], (stats, learner.log())
        evaluated = [m for m in metrics if math.isfinite(m["test_success"])]
        assert len(evaluated) >= 2, (metrics, learner.log())
        assert evaluated[-1]["env_steps"] > evaluated[0]["env_steps"] and evaluated[-1]["updates"] > 0
        # Both actor hosts are seen through the router (their actor_status queryables answer).
        status = hosts.run(
            "d",
            [sys.executable, "-m", "d2sr.cli.main", "status", "--run", run_name, *client("operator")],
            60,
        )
        assert status.returncode == 0, status.stderr
        assert "hostc-0" in status.stdout and "hostd-0" in status.stdout, status.stdout

        # The ACL refuses a switch with actor credentials; the learner never hears of it.
        switch = [sys.executable, "-m", "d2sr.cli.main", "switch", "--run", run_name, "--timeout", "5"]
        refused = hosts.run("c", [*switch, *client("actor")], 60)
        assert refused.returncode != 0, refused.stdout
        assert "no answer" in refused.stderr, refused.stderr
        assert "switch requested" not in learner.log()

        accepted = hosts.run("d", [*switch, *client("operator")], 60)
        assert accepted.returncode == 0, (accepted.stdout, accepted.stderr, learner.log())
        assert "switched run" in accepted.stdout and "sparse" in accepted.stdout, accepted.stdout
        wait_until(lambda: "switch requested by an operator" in learner.log(), 10, "the learner's switch log")

        for proc in (*actors, learner, replay, router):
            assert proc.terminate() == 0, proc.log()
    finally:
        for proc in started:
            if proc.alive():
                proc.proc.kill()
                proc.proc.wait()
