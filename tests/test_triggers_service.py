"""The triggers in real runs (`d2sr train`, FetchReach-v4): the switch comes from the plateau
rule, a second reset follows, both show in metrics.csv and on the bus, and a kill -9 of the
learner after the second reset plus --resume makes no third; and a warm-up after the reset
pauses the actors, goes on after a stop and --resume, then collection resumes."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from support.bus import control
from support.processes import free_port, run_d2sr, wait_until

from d2sr.core import codec
from d2sr.core.config import ServiceConfig
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, open_session, query_one
from d2sr.v1.learner_pb2 import LearnerMetrics
from d2sr.v1.replay_pb2 import ReplayStats

BIN = Path(sys.executable).parent
SMALL = """
[learner]
episodes_per_epoch = 4
eval_episodes = 4
batch_size = 64
hidden_sizes = [64, 64]
weights_every = 10
[train]
updates_per_episode = 15.625
[replay]
min_size_to_sample = 200
"""
PLATEAU = ["--switch-trigger", "plateau", "--plateau-epochs", "2", "--reset-plateau-epochs", "3", "--min-switch-epoch", "2",
           "--resets", "2"]  # fmt: skip


def rows(run_dir: Path) -> list[dict[str, str]]:
    try:
        with open(run_dir / "metrics.csv", newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def learner_pid(run_dir: Path) -> int | None:
    """The learner process of the `d2sr train` writing `run_dir` (it runs in its own session)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"d2sr.learner.main" in cmdline and str(run_dir / "config.yaml").encode() in cmdline:
            return int(entry.name)
    return None


@pytest.mark.slow
def test_plateau_switch_then_a_second_reset_survives_kill_and_resume(tmp_path: Path) -> None:
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL)
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    run_dir = tmp_path / "plateau"
    args = ["--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1", "--no-multicast", "--config", str(settings),
            "--run", "plateau", "--runs-dir", str(tmp_path), "--epochs", "40", "--switch-epoch", "30", *PLATEAU]  # fmt: skip
    # No restarts (--restart-budget 0): the learner killed below stops the run, and the resume is a command's.
    first = subprocess.Popen(
        [str(BIN / "d2sr"), "train", *args, "--restart-budget", "0", "--hub", hub],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    # Listen on the bus as an outside client would: LearnerMetrics carry the resets and triggers.
    seen: list[LearnerMetrics] = []
    lock = threading.Lock()

    def on_metrics(sample: zenoh.Sample) -> None:
        with lock:
            seen.append(codec.parse(LearnerMetrics, sample.payload.to_bytes()))

    time.sleep(3)  # the hub listens once `d2sr train` is up
    session = open_session(ServiceConfig(connect=(hub,), multicast=False))
    subscriber = session.declare_subscriber(Keys("plateau").metrics, on_metrics)
    try:
        wait_until(
            lambda: any(r["trigger"].startswith("reset 2") for r in rows(run_dir)), 400, "a second reset in metrics.csv"
        )

        def reset_2_on_bus() -> bool:
            with lock:
                return any(m.trigger.startswith("reset 2") for m in seen)

        # The learner writes the row before it publishes it: a kill in between would lose the message.
        wait_until(reset_2_on_bus, 30, "the second reset's LearnerMetrics on the bus")
        pid = learner_pid(run_dir)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert first.wait(60) != 0  # the learner died: train stops the rest and says so
    finally:
        first.kill()
        subscriber.undeclare()
        session.close()

    before = rows(run_dir)
    switch = [r for r in before if r["trigger"].startswith("switch")]
    resets = [r for r in before if r["trigger"].startswith("reset")]
    assert len(switch) == 1 and "plateaued" in switch[0]["trigger"], [r["trigger"] for r in before]
    assert int(switch[0]["epoch"]) < 30  # the plateau, not the backstop
    assert int(switch[0]["epoch"]) >= 2  # never before the minimum
    assert len(resets) == 1 and resets[0]["resets"] == "1"  # the row's epoch trained before it
    assert switch[0]["phase"] == "dense" and switch[0]["resets"] == "0"
    # The second reset came after a plateau of its own, longer, window: 3 epochs and one before them.
    assert int(resets[0]["epoch"]) - int(switch[0]["epoch"]) >= 4
    assert "in the last 3 epochs" in resets[0]["trigger"] and "in the last 2 epochs" in switch[0]["trigger"]
    with lock:
        bus = {(m.epoch, m.resets, m.trigger) for m in seen}
        first_seen = min(m.epoch for m in seen)
    assert (int(resets[0]["epoch"]), 1, resets[0]["trigger"]) in bus
    # The subscriber joins a few seconds in, on a fast machine after the switch (epoch 2 at the
    # earliest): the switch must be on the bus only if it came after the first message seen.
    if int(switch[0]["epoch"]) >= first_seen:
        assert (int(switch[0]["epoch"]), 0, switch[0]["trigger"]) in bus

    # Resume: the counters and the last reset come back from the checkpoint; no third reset.
    second = run_d2sr("train", "--resume", str(run_dir), "--epochs", str(int(before[-1]["epoch"]) + 5),
                      "--hub", f"tcp/127.0.0.1:{free_port()}", timeout=400)  # fmt: skip
    assert second.returncode == 0, second.stdout + second.stderr
    after = rows(run_dir)
    assert len(after) > len(before)
    assert [r["trigger"] for r in after if r["trigger"].startswith("reset")] == [resets[0]["trigger"]]
    assert {r["resets"] for r in after[len(before) :]} == {"2"}
    assert (run_dir / "curve.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_the_warmup_pauses_the_actors_goes_on_after_a_stop_then_collection_resumes(tmp_path: Path) -> None:
    """`--reset-warmup-updates U`: right after the switch's reset the replay says the actors pause
    while any of the U updates is left, and no episode but the one in flight arrives meanwhile.
    A stop in the middle of it (a session's end) and --resume give the rest: the learner
    checkpoints what it is still owed and asks the fresh replay for it. All U are made (counted
    apart, and in `updates`), and collection resumes."""
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL)
    hub = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "warm"
    warmup = 3000
    args = ["--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1", "--no-multicast", "--config", str(settings),
            "--run", "warm", "--runs-dir", str(tmp_path), "--epochs", "6", "--switch-epoch", "2",
            "--reset-warmup-updates", str(warmup)]  # fmt: skip

    def start(*train_args: str) -> subprocess.Popen:
        return subprocess.Popen(
            [str(BIN / "d2sr"), "train", *train_args, "--hub", hub], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )

    # Per start: (warmup_left, inserted_episodes, inserts_paused, warmup_batches) of the replay.
    polls: dict[str, list[tuple[int, int, bool, int]]] = {"first": [], "resumed": []}
    train = start(*args)
    time.sleep(3)  # the hub listens once `d2sr train` is up
    session = open_session(ServiceConfig(connect=(hub,), multicast=False))
    try:

        def poll(start_name: str) -> ReplayStats | None:
            if train.poll() is not None:
                last = {name: seen[-5:] for name, seen in polls.items()}
                raise AssertionError(f"d2sr train ended ({train.returncode}) too early; last polls {last}")
            try:
                stats = codec.parse(ReplayStats, query_one(session, Keys("warm").replay_stats, timeout_s=2.0))
            except (TransportError, codec.CodecError):
                return None
            polls[start_name].append(
                (stats.warmup_left, stats.inserted_episodes, stats.inserts_paused, stats.warmup_batches)
            )
            return stats

        def under_way() -> bool:
            stats = poll("first")
            return stats is not None and stats.warmup_left > 0 and stats.warmup_batches >= 300

        wait_until(under_way, 300, "the warm-up under way")
        status = control(session, "warm", "status").message  # what `d2sr status` shows of the learner
        assert "warm-up: " in status and "updates owed" in status and "lost" not in status, status
        train.send_signal(signal.SIGTERM)
        output = train.communicate(timeout=120)[0].decode()
        assert train.returncode == 0 and "continue with" in output, output

        train = start("--resume", str(run_dir))

        def served_and_resumed() -> bool:
            stats = poll("resumed")
            during = [n for left, n, _, _ in polls["resumed"] if left > 0]
            return (
                stats is not None
                and bool(during)
                and stats.warmup_left == 0
                and stats.inserted_episodes > during[-1] + 2
            )

        wait_until(served_and_resumed, 300, "the rest of the warm-up served and collection resumed")
        output = train.communicate(timeout=300)[0].decode()
        assert train.returncode == 0, output
    finally:
        train.kill()
        session.close()

    for name, seen in polls.items():
        warming = [(n, paused) for left, n, paused, _ in seen if left > 0]
        assert len(warming) >= 3, (name, seen)  # long enough to be watched, before the stop and after it
        assert all(paused for _, paused in warming), (name, seen)
        assert warming[-1][0] - warming[0][0] <= 1, (name, seen)  # the episode in hand when the pause came
    log = (run_dir / "logs" / "learner.log").read_text()
    assert f"warm-up of {warmup} updates" in log
    (left,) = [int(line.split(": ")[-1].split()[0]) for line in log.splitlines() if "warm-up goes on after" in line]
    assert 0 < left < warmup  # the rest, not all of it again (the rows below: the two parts make U)
    assert max(b for _, _, _, b in polls["resumed"]) == left  # what the fresh replay granted
    replay_log = (run_dir / "logs" / "replay.log").read_text()
    assert f"warm-up grant 1: {warmup} updates" in replay_log and f"warm-up grant 2: {left} updates" in replay_log
    table = rows(run_dir)
    (switch,) = [r for r in table if r["trigger"].startswith("switch")]
    assert switch["epoch"] == "2" and switch["warmup_updates"] == "0"
    after = table[table.index(switch) + 1 :]
    # Before the stop and after it: U in all. On loopback no warm-up batch is lost; one whose reply
    # was overtaken by the first batch at the ratio is logged as "not received" and counted when it comes.
    assert after and after[-1]["warmup_updates"] == str(warmup)
    assert int(after[-1]["updates"]) - int(switch["updates"]) >= warmup  # in `updates` too
    assert int(table[-1]["episodes"]) > int(after[0]["episodes"])  # collection went on
    assert {r["moved_episodes"] for r in table} == {""}  # FetchReach has no object: left out, not 0
    # Across the stop and the resume, each epoch's count is what the running total gained.
    reached = [int(r["reached_episodes"]) for r in table]
    assert [int(r["epoch_reached"]) for r in table[1:]] == [b - a for a, b in zip(reached, reached[1:], strict=False)]
