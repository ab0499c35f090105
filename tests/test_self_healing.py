"""`d2sr train` heals itself: its replay, then its learner, then its actor service are killed
with SIGKILL a few epochs apart and the run ends by itself with every epoch done once (exit
status 0, no command typed in between), `d2sr status` and metrics.csv counting the restarts; a
learner killed in the middle of an epoch re-does the updates lost since its checkpoint, so the
run's updates per episode hold; a service that refuses its settings (exit 2) is never started
again; the restart policy's budget and backoff (d2sr.training.supervisor)."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from support import SMALL_RUN, descendants, free_port, wait_until

from d2sr.core import checkpoint, codec
from d2sr.core import run_dir as run_files
from d2sr.core.config import ServiceConfig
from d2sr.core.episode_log import read_episodes
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, open_session, query_one
from d2sr.replay.rate_limiter import default_error_buffer
from d2sr.training.supervisor import RestartLedger, RestartPolicy, describe_exit, judge
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest

BIN = Path(sys.executable).parent
EPOCHS = 12
KILLS = ((2, "replay"), (5, "learner"), (8, "actor"))
"""(after which epoch's row, which service's main process)."""


def rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / run_files.METRICS_FILE
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def service_pid(train_pid: int, service: str) -> int | None:
    """The pid of the running `python -m d2sr.<service>.main` under `d2sr train`."""
    for pid in descendants(train_pid):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"d2sr.{service}.main".encode() in cmdline:
            return pid
    return None


def logs(run_dir: Path) -> str:
    return "".join(f"\n--- {p.name}\n{p.read_text()[-4000:]}" for p in sorted((run_dir / "logs").glob("*.log")))


@pytest.mark.slow
def test_replay_learner_and_actor_killed_in_turn_and_the_run_ends_whole(tmp_path: Path) -> None:
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL_RUN)
    run_dir = tmp_path / "healing"
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = [str(BIN / "d2sr"), "train", "--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1",
            "--no-multicast", "--hub", hub, "--config", str(settings),
            "--run", "healing", "--runs-dir", str(tmp_path), "--epochs", str(EPOCHS), "--switch-epoch", "4"]  # fmt: skip
    train = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed: dict[str, int] = {}
    try:
        for epoch, service in KILLS:
            wait_until(lambda e=epoch: len(rows(run_dir)) >= e, 240, f"epoch {epoch}")
            pid = wait_until(lambda s=service: service_pid(train.pid, s), 60, f"the {service} process")
            assert isinstance(pid, int)
            os.kill(pid, signal.SIGKILL)
            killed[service] = pid
            if service == "learner":  # `d2sr status` tells of the restarts, once the new learner trains
                wait_until(lambda e=epoch: len(rows(run_dir)) > e, 240, "an epoch of the restarted learner")
                status = subprocess.run(
                    [str(BIN / "d2sr"), "status", "--run", "healing", "--connect", hub, "--no-multicast"],
                    capture_output=True, text=True, timeout=60,
                )  # fmt: skip
                assert "2 service restart(s) in this run" in status.stdout, status.stdout + status.stderr
        out, _ = train.communicate(timeout=600)
    finally:
        if train.poll() is None:
            train.kill()
            train.wait()
    assert train.returncode == 0, out + logs(run_dir)
    assert f"done: {EPOCHS} epochs" in out and "3 service restart(s)" in out, out

    epochs = [int(r["epoch"]) for r in rows(run_dir)]
    assert epochs == list(range(1, EPOCHS + 1)), "every epoch written once, in order"
    assert int(rows(run_dir)[-1]["service_restarts"]) == 3
    assert rows(run_dir)[-1]["phase"] == "sparse" and int(rows(run_dir)[-1]["resets"]) == 1, "switched, reset once"

    restarts = run_files.service_restarts(run_dir)
    assert [r["services"] for r in restarts] == [["replay"], ["learner"], ["actor"]]
    assert all("killed by SIGKILL" in r["cause"] for r in restarts)
    starts = run_files.starts(run_dir)
    assert [s["start"] for s in starts] == [0, 1, 2, 3], "each restart a start of its own"
    config = yaml.safe_load((run_dir / run_files.CONFIG_FILE).read_text())
    assert config["actor"]["start"] == 3

    # The replays' logs: no env seed drawn twice, so no episode stored twice either (an episode's
    # id, actor and index, starts again with each start of the actor service).
    episodes = [
        Episode.FromString(data) for log in run_files.episode_logs(run_dir) for _, data, _ in read_episodes(log)
    ]
    assert len(run_files.episode_logs(run_dir)) == 2, "the restarted replay opened a log of its own"
    seeds = [e.seed for e in episodes]
    assert len(set(seeds)) == len(seeds), "no env seed used twice"
    assert len(episodes) >= EPOCHS * 4, "every epoch's episodes are in the logs"


@pytest.mark.slow
def test_a_learner_killed_mid_epoch_redoes_the_updates_lost_since_its_checkpoint(tmp_path: Path) -> None:
    """The learner checkpoints at every epoch's end; killed 150 updates after one (of an epoch's
    187.5), it comes back with the checkpoint's count, the replay gives those updates back, and
    the run's updates at the ratio are the target's for every episode stored after the prefill,
    within the rate limiter's error buffer (without the give-back they fall 150 short: more than it)."""
    upe, per_epoch, epochs = 15.625, 12, 6
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL_RUN.replace("episodes_per_epoch = 4", f"episodes_per_epoch = {per_epoch}"))
    run_dir = tmp_path / "redo"
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = [str(BIN / "d2sr"), "train", "--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1",
            "--no-multicast", "--hub", hub, "--config", str(settings),
            "--run", "redo", "--runs-dir", str(tmp_path), "--epochs", str(epochs)]  # fmt: skip
    train = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    session = open_session(ServiceConfig(connect=(hub,), multicast=False))

    def live_updates() -> int | None:
        try:
            reply = query_one(session, Keys("redo").control, ControlRequest(command="status").SerializeToString())
        except TransportError:
            return None
        return int(codec.parse(ControlReply, reply).updates)

    try:
        wait_until(lambda: len(rows(run_dir)) >= 2, 240, "epoch 2")
        checkpointed = int(rows(run_dir)[-1]["updates"])
        wait_until(lambda: (live_updates() or 0) >= checkpointed + 150, 120, "150 updates past the checkpoint")
        assert len(rows(run_dir)) == 2, "killed within epoch 3"
        pid = wait_until(lambda: service_pid(train.pid, "learner"), 60, "the learner process")
        assert isinstance(pid, int)
        os.kill(pid, signal.SIGKILL)
        out, _ = train.communicate(timeout=600)
    finally:
        session.close()
        if train.poll() is None:
            train.kill()
            train.wait()
    assert train.returncode == 0, out + logs(run_dir)
    table = rows(run_dir)
    assert [int(r["epoch"]) for r in table] == list(range(1, epochs + 1))
    assert "given back, to re-do" in (run_dir / "logs" / "replay.log").read_text()
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "episodes after the checkpoint: counted" in learner_log, learner_log[-3000:]

    prefill = checkpoint.load(checkpoint.path_in(run_dir))["progress"]["prefill_episodes"]
    last = table[-1]
    at_ratio = int(last["updates"]) - int(last["warmup_updates"] or 0)
    owed = upe * (int(last["episodes"]) - prefill)
    assert abs(at_ratio - owed) <= default_error_buffer(upe) + upe, (at_ratio, owed)
    stored = sum(1 for log in run_files.episode_logs(run_dir) for _ in read_episodes(log))
    # Counted: all but the prefill and what the actors stored after the learner's last batch (the
    # rate limiter lets them run ahead by its error buffer); uncounted, the ~10 since the checkpoint.
    ahead = default_error_buffer(upe) / upe + 2
    assert int(last["episodes"]) <= stored <= int(last["episodes"]) + prefill + ahead, (stored, last["episodes"])


@pytest.mark.slow
def test_a_service_that_refuses_its_settings_is_not_restarted(tmp_path: Path) -> None:
    """A learner that exits 2 (here: its checkpoint's networks are of another size) ends the run with 2 at
    once, no restart recorded."""
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL_RUN)
    common = ["--profile", "cpu", "--actors", "1", "--no-multicast", "--config", str(settings),
              "--runs-dir", str(tmp_path), "--epochs", "1"]  # fmt: skip
    first = subprocess.run(
        [str(BIN / "d2sr"), "train", "--env", "FetchReach-v4", *common, "--run", "a", "--hub", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert first.returncode == 0, first.stdout + first.stderr
    config = tmp_path / "a" / run_files.CONFIG_FILE
    data = yaml.safe_load(config.read_text())
    data["learner"]["hidden_sizes"] = [16, 16]  # the checkpoint's networks no longer fit
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    started = time.monotonic()
    second = subprocess.run(
        [str(BIN / "d2sr"), "train", "--resume", str(tmp_path / "a"), "--epochs", "2", "--hub", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert second.returncode == 2, second.stdout + second.stderr + logs(tmp_path / "a")
    assert "learner exit status 2" in second.stderr
    assert run_files.service_restarts(tmp_path / "a") == []
    assert time.monotonic() - started < 120


def test_judge_restarts_the_dead_and_never_a_refusal() -> None:
    assert judge({}).action == "run"
    assert judge({"learner": 0}).action == "done"
    sigkill = -signal.SIGKILL
    verdict = judge({"actor": sigkill, "replay": 1})
    assert (verdict.action, verdict.services) == ("restart", ("replay", "actor"))
    assert "actor killed by SIGKILL" in verdict.cause and "replay exit status 1" in verdict.cause
    refused = judge({"replay": 2, "actor": sigkill})
    assert (refused.action, refused.code) == ("stop", 2)
    stopped = judge({"actor": 0})
    assert (stopped.action, stopped.code) == ("stop", 1), "an actor stopped from outside is an operator's stop"


def test_describe_exit_names_the_signal() -> None:
    assert describe_exit(-signal.SIGKILL) == "killed by SIGKILL"
    assert describe_exit(3) == "exit status 3"
    assert describe_exit(-200) == "killed by signal 200"


def test_the_ledger_spends_its_budget_in_a_sliding_window_with_doubling_backoff() -> None:
    now = [0.0]
    ledger = RestartLedger(RestartPolicy(budget=3, window_s=100, first_delay_s=1, max_delay_s=3), clock=lambda: now[0])
    delays = []
    for _ in range(3):
        assert ledger.allowed()
        delays.append(ledger.delay_s())
        ledger.record()
        now[0] += 10
    assert delays == [1, 2, 3], "doubling, capped"
    assert not ledger.allowed(), "a fourth restart within 100 s is past the budget"
    now[0] = 101  # the first restart (t=0) leaves the window
    assert ledger.allowed() and ledger.recent() == 2
    assert ledger.total == 3


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"budget": -1}, "restart budget must be >= 0"),
        ({"window_s": 0}, "restart window must be > 0"),
        ({"first_delay_s": 5, "max_delay_s": 1}, "restart delays must satisfy"),
    ],
)
def test_the_policy_refuses_settings_that_make_no_sense(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RestartPolicy(**settings)


def test_a_negative_restart_budget_fails_before_anything_starts(tmp_path: Path) -> None:
    out = subprocess.run(
        [str(BIN / "d2sr"), "train", "--env", "FetchReach-v4", "--restart-budget", "-1", "--runs-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "restart_budget must be >= 0" in out.stderr
    assert not any(tmp_path.iterdir())
