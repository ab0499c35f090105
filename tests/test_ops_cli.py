"""`d2sr status` and `d2sr switch` against real replay, learner and actor processes."""

from __future__ import annotations

import csv
import re
from collections.abc import Callable
from functools import partial
from pathlib import Path

import pytest
import zenoh
from support.processes import ServiceProcess, run_d2sr, wait_until

ENV = "FetchReach-v4"


d2sr = partial(run_d2sr, timeout=60)


@pytest.mark.slow
def test_status_then_switch_then_a_second_switch(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    common = ["--run", run_name, "--env", ENV, "--profile", "cpu", *connect_args]
    replay = service("d2sr.replay.main", *common, "--min-size-to-sample", "200", "--updates-per-episode", "16")
    replay.wait_for_log("replay ready", 60)
    learner = service(
        "d2sr.learner.main", *common, "--out-dir", str(tmp_path / "run"), "--episodes-per-epoch", "4",
        "--eval-episodes", "1", "--switch-epoch", "0", "--batch-size", "64",
    )  # fmt: skip
    actor = service("d2sr.actor.main", *common, "--n", "1", "--id-prefix", "ops")
    learner.wait_for_log("learner ready", 90)
    actor.wait_for_log("actor ready", 60)
    wait_until(lambda: "epoch 1/" in learner.log(), 120, "the learner's first epoch")

    status = d2sr("status", "--run", run_name, *connect_args)
    assert status.returncode == 0, status.stdout + status.stderr
    lines = status.stdout.splitlines()
    assert lines[0] == f"run '{run_name}': 1 actor, 1 learner, 1 replay alive", status.stdout
    assert any(line.startswith("replay ") and "phase dense" in line and "method d2sr/r3" in line for line in lines)
    assert any("batches/s, target 16 an episode" in line for line in lines), lines
    assert any(line.startswith("learner ") and f"d2sr on {ENV}" in line for line in lines)
    assert any(re.match(r"epoch    \d+: test success \S+ \(distance \S+\), critic loss ", line) for line in lines), (
        status.stdout
    )
    assert any(line.startswith("actor    ops-0:") and "steps/s" in line for line in lines)
    # What the replay received from the actor, and that none of its episodes went missing.
    received = [line for line in lines if line.startswith("received ")]
    assert len(received) == 1 and re.match(
        r"received ops-0: [1-9][\d,]* episodes, 0 gaps, newest: restarts 0, index ", received[0]
    ), status.stdout

    switched = d2sr("switch", "--run", run_name, *connect_args)
    assert switched.returncode == 0, switched.stderr
    assert switched.stdout.startswith(f"switched run '{run_name}' to sparse at ")
    assert "networks reset: yes" in switched.stdout
    again = d2sr("switch", "--run", run_name, *connect_args)
    assert again.returncode == 1 and "not switched: already switched" in again.stderr

    after = d2sr("status", "--run", run_name, *connect_args)
    assert "(switched)" in after.stdout and "phase sparse" in after.stdout

    # metrics.csv says who switched, in the row of the epoch the switch fell in, and only there.
    def rows() -> list[dict[str, str]]:
        with open(tmp_path / "run" / "metrics.csv", newline="") as f:
            return list(csv.DictReader(f))

    wait_until(lambda: any(r["phase"] == "sparse" for r in rows()), 120, "an epoch row after the switch")
    assert [(r["phase"], r["trigger"]) for r in rows() if r["trigger"]] == [
        ("sparse", "switch: an operator's d2sr switch")
    ]


def test_status_lines_for_what_the_replay_received() -> None:
    """Per actor, sorted: gaps are flagged as loss; out-of-order and restarted sequences appear
    only when they happened; the "*" bucket of untracked ids has no sequence to show."""
    from d2sr.operations import received_lines
    from d2sr.v1.replay_pb2 import ActorCounts, ReplayStats

    stats = ReplayStats()
    stats.actors["b-1"].CopyFrom(ActorCounts(episodes=1200, gaps=3, restarts=1, next_index=40, out_of_order=2))
    stats.actors["a-0"].CopyFrom(ActorCounts(episodes=50, restarts=0, next_index=50))
    stats.actors["*"].CopyFrom(ActorCounts(episodes=7))
    assert received_lines(stats) == [
        "received *: 7 episodes, 0 gaps",
        "received a-0: 50 episodes, 0 gaps, newest: restarts 0, index 49",
        "received b-1: 1,200 episodes, 3 gaps (episodes lost in transport), 2 out of order, newest: restarts 1, index 39",
    ]
