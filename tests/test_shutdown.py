"""Shutdown and ports: every service (replay, learner, actor, router, `d2sr train`) exits with
code 0 after SIGTERM and leaves no process behind; a `--listen` endpoint that
is already taken is a clear error (exit 1, the endpoint named); a learner with no replay says
that it waits (and still stops on SIGTERM); operator commands time out with a clear message
(tests/test_cli.py covers `d2sr switch` / `d2sr status` without peers). All of them stop
through d2sr.core.shutdown, tested in-process here.

The time limits are generous on purpose: they catch a process that ignores SIGTERM or hangs,
not a slow one on a busy machine.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from support.processes import ServiceProcess, free_port, group_members, wait_until

from d2sr.core.shutdown import stop_on_signals

ENV = "FetchReach-v4"


def descendants(pid: int) -> list[int]:
    """Live processes below `pid` (children in their own sessions included), from /proc."""
    parent: dict[int, int] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if fields[0] != "Z":
                parent[int(name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        kids = [c for c, p in parent.items() if p in frontier]
        found += kids
        frontier = kids
    return found


STOP_S = 60.0
"""Long enough for a checkpoint and the actor supervisor's grace period on a loaded machine."""


def stop_cleanly(proc: ServiceProcess, within_s: float = STOP_S) -> None:
    """SIGTERM; exit code 0 (SIGKILL and fail after `within_s`); nothing of its process group left."""
    assert proc.terminate(within_s) == 0, proc.log()
    wait_until(lambda: not group_members(proc.pid), 15, f"every process of {proc.module} to exit")
    assert "Traceback" not in proc.log_path.read_text(errors="replace")


def test_a_signal_sets_the_event_and_restore_puts_the_old_handlers_back() -> None:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for sig in (signal.SIGINT, signal.SIGTERM):
        stop = threading.Event()
        restore = stop_on_signals(stop)
        try:
            os.kill(os.getpid(), sig)  # handled in the main thread at the next bytecode
            assert stop.wait(5), signal.Signals(sig).name
        finally:
            restore()
        assert {s: signal.getsignal(s) for s in before} == before


def test_off_the_main_thread_nothing_is_installed() -> None:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    restores = []
    thread = threading.Thread(target=lambda: restores.append(stop_on_signals(threading.Event())))
    thread.start()
    thread.join(10)
    assert len(restores) == 1 and {s: signal.getsignal(s) for s in before} == before
    restores[0]()  # a no-op, safe to call


@pytest.mark.slow
def test_every_service_stops_on_sigterm_with_nothing_left(
    service: Callable[..., ServiceProcess], connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    common = ("--run", run_name, *connect_args)
    replay = service("d2sr.replay.main", *common, "--env", ENV, "--min-size-to-sample", "100", "--no-rate-limit")
    replay.wait_for_log("replay ready", 60)
    learner = service(
        "d2sr.learner.main",
        *common,
        *("--env", ENV, "--profile", "cpu", "--hidden-sizes", "16", "--batch-size", "32"),
        *("--out-dir", str(tmp_path / "run")),
    )
    actor = service("d2sr.actor.main", *common, "--env", ENV, "--n", "2", "--id-prefix", "s")
    router = service("d2sr.cli.router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-multicast")
    learner.wait_for_log("learner ready", 90)
    router.wait_for_log("router ready", 30)
    wait_until(lambda: actor.log().count("ready: slot") == 2, 60, "both actor workers ready")
    # Busy services: the learner is training, the actors collecting, the replay serving both.
    for proc in (actor, learner, replay, router):
        stop_cleanly(proc)
    assert (tmp_path / "run" / "checkpoint.pt").is_file()  # the learner checkpointed on its way out


@pytest.mark.slow
def test_d2sr_train_stops_on_sigterm_with_every_child(
    service: Callable[..., ServiceProcess], run_name: str, tmp_path: Path
) -> None:
    hub = f"tcp/127.0.0.1:{free_port()}"
    train = service(
        "d2sr.cli.main",
        *("train", "--env", ENV, "--run", run_name, "--actors", "1", "--runs-dir", str(tmp_path / "runs")),
        *("--hub", hub, "--no-multicast", "--profile", "cpu", "--epochs", "50"),
    )
    learner_log = tmp_path / "runs" / run_name / "logs" / "learner.log"
    wait_until(
        lambda: learner_log.is_file() and "learner ready" in learner_log.read_text(), 120, "the run's learner ready"
    )
    children = wait_until(lambda: len(d := descendants(train.pid)) >= 4 and d, 30, "replay, learner, actor, worker")
    stop_cleanly(train, 3 * STOP_S)  # it stops its three services one after the other
    wait_until(lambda: not [c for c in children if os.path.exists(f"/proc/{c}")], 15, "every child of d2sr train gone")
    assert "continue with: d2sr train --resume" in train.log_path.read_text(errors="replace")


@pytest.fixture
def taken_port() -> Iterator[str]:
    """An endpoint some other program listens on."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield f"tcp/127.0.0.1:{sock.getsockname()[1]}"


@pytest.mark.parametrize(
    "module",
    ["d2sr.replay.main", "d2sr.learner.main", "d2sr.cli.router", "d2sr.actor.main"],
)
def test_a_taken_listen_endpoint_is_a_clear_error(
    service: Callable[..., ServiceProcess], taken_port: str, module: str
) -> None:
    extra = ["--env", ENV] if module != "d2sr.cli.router" else []
    if module == "d2sr.actor.main":
        extra += ["--n", "1"]
    proc = service(module, "--listen", taken_port, "--no-multicast", *extra)
    code = proc.proc.wait(60)
    log = proc.log()
    assert code == 1, log
    assert taken_port in log and "Address already in use" in log
    wait_until(lambda: not group_members(proc.pid), 15, f"every process of {module} to exit")


def test_learner_without_replay_says_it_waits_and_still_stops(
    service: Callable[..., ServiceProcess], connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    learner = service(
        "d2sr.learner.main", "--run", run_name, "--env", ENV, "--out-dir", str(tmp_path / "run"), *connect_args
    )
    learner.wait_for_log(f"waiting for a replay on run '{run_name}'", 60)
    assert learner.alive()
    stop_cleanly(learner)


def test_sigint_to_the_group_stops_a_replay_too(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str
) -> None:
    replay = service("d2sr.replay.main", "--run", run_name, "--env", ENV, *connect_args)
    replay.wait_for_log("replay ready", 60)
    os.killpg(replay.pid, signal.SIGINT)  # Ctrl-C in a terminal
    assert replay.proc.wait(STOP_S) == 0
    wait_until(lambda: not group_members(replay.pid), 15, "every process of the replay to exit")
