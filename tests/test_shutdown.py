"""Shutdown and ports: every service (replay, learner, actor, router, `d2sr train`) exits with
code 0 within a few seconds of SIGTERM and leaves no process behind; a `--listen` endpoint that
is already taken is a clear error (exit 1, the endpoint named); a learner with no replay says
that it waits (and still stops on SIGTERM); operator commands time out with a clear message
(tests/test_cli.py covers `d2sr switch` / `d2sr status` without peers).
"""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from support import ServiceProcess, free_port, group_members, wait_until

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


def stop_cleanly(proc: ServiceProcess, within_s: float) -> float:
    """SIGTERM; exit code 0 within `within_s`; nothing of its process group left. Returns the time taken."""
    started = time.monotonic()
    assert proc.terminate(within_s + 5) == 0, proc.log()
    took = time.monotonic() - started
    assert took < within_s, f"{proc.module} took {took:.1f} s to stop"
    wait_until(lambda: not group_members(proc.pid), 3, f"every process of {proc.module} to exit")
    assert "Traceback" not in proc.log_path.read_text(errors="replace")
    return took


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
    times = {}
    # Busy services: the learner is training, the actors collecting, the replay serving both.
    for name, proc in (("actor", actor), ("learner", learner), ("replay", replay), ("router", router)):
        times[name] = stop_cleanly(proc, 10.0)
    assert (tmp_path / "run" / "checkpoint.pt").is_file()  # the learner checkpointed on its way out
    print("\nSIGTERM -> exit 0:", ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))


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
    took = stop_cleanly(train, 20.0)
    wait_until(lambda: not [c for c in children if os.path.exists(f"/proc/{c}")], 5, "every child of d2sr train gone")
    assert "continue with: d2sr train --resume" in train.log_path.read_text(errors="replace")
    print(f"\nd2sr train: SIGTERM -> exit 0 in {took:.1f} s, no child left")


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
    wait_until(lambda: not group_members(proc.pid), 5, f"every process of {module} to exit")


def test_learner_without_replay_says_it_waits_and_still_stops(
    service: Callable[..., ServiceProcess], connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    learner = service(
        "d2sr.learner.main", "--run", run_name, "--env", ENV, "--out-dir", str(tmp_path / "run"), *connect_args
    )
    learner.wait_for_log(f"waiting for a replay on run '{run_name}'", 60)
    assert learner.alive()
    stop_cleanly(learner, 5.0)


def test_sigint_to_the_group_stops_a_replay_too(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str
) -> None:
    replay = service("d2sr.replay.main", "--run", run_name, "--env", ENV, *connect_args)
    replay.wait_for_log("replay ready", 60)
    os.killpg(replay.pid, signal.SIGINT)  # Ctrl-C in a terminal
    assert replay.proc.wait(8) == 0
    wait_until(lambda: not group_members(replay.pid), 3, "every process of the replay to exit")
