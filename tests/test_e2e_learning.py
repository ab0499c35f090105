"""End to end: real replay, actor (2 env workers) and learner processes over Zenoh on loopback
learn FetchReach-v4 with the `cpu` profile. An operator's `switch` mid-run is acknowledged,
the replay's phase changes, and after the D2SR reset the policy reaches >= 0.9 test success
again within a bounded env-step budget. Also checks the per-epoch logs (CSV, TensorBoard,
LearnerMetrics on the bus)."""

from __future__ import annotations

import csv
import math
import queue
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from support.processes import ServiceProcess

from d2sr.core import codec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.transport import query_one, subscribe
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest, LearnerMetrics
from d2sr.v1.replay_pb2 import ReplayStats

pytestmark = pytest.mark.slow  # a whole learning run

ENV = "FetchReach-v4"
EPISODES_PER_EPOCH = 10
SWITCH_AFTER_EPOCH = 4
MAX_EPOCHS = 40  # the env-step budget: 40 epochs x 10 episodes x 50 steps = 20k steps
UPDATES_PER_EPISODE = 16.0  # of batch 256 (the cpu profile)
TIME_LIMIT_S = 240.0


def test_fetch_reach_learns_switches_and_relearns(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    keys = Keys(run_name)
    metrics: queue.Queue[LearnerMetrics] = queue.Queue()
    sub = subscribe(hub, keys.metrics, lambda s: metrics.put(codec.parse(LearnerMetrics, s.payload.to_bytes())))
    common = ["--run", run_name, "--profile", "cpu", *connect_args]
    replay = service(
        "d2sr.replay.main",
        *common,
        "--env",
        ENV,
        "--updates-per-episode",
        str(UPDATES_PER_EPISODE),
        "--min-size-to-sample",
        "500",
    )
    replay.wait_for_log("replay ready", 60)
    out = tmp_path / "run"
    learner = service(
        "d2sr.learner.main",
        *common,
        "--env",
        ENV,
        "--out-dir",
        str(out),
        "--episodes-per-epoch",
        str(EPISODES_PER_EPOCH),
        "--epochs",
        str(MAX_EPOCHS),
        "--switch-epoch",
        "0",
        "--eval-timeout-s",
        "30",
    )
    learner.wait_for_log("learner ready", 90)
    actor = service("d2sr.actor.main", *common, "--env", ENV, "--n", "2", "--id-prefix", "e2e")
    actor.wait_for_log("actor ready", 60)

    seen: list[LearnerMetrics] = []
    switch_reply: ControlReply | None = None
    deadline = time.monotonic() + TIME_LIMIT_S
    while time.monotonic() < deadline:
        try:
            m = metrics.get(timeout=1.0)
        except queue.Empty:
            assert learner.alive() and replay.alive() and actor.alive(), learner.log()[-3000:]
            continue
        seen.append(m)
        if switch_reply is None and m.epoch >= SWITCH_AFTER_EPOCH:
            request = ControlRequest(command="switch").SerializeToString()
            switch_reply = codec.parse(ControlReply, query_one(hub, keys.control, request, timeout_s=30))
            assert switch_reply.ok, switch_reply.message
            assert switch_reply.phase == SPARSE and switch_reply.reset_done and switch_reply.switched
            stats = codec.parse(ReplayStats, query_one(hub, keys.replay_stats, timeout_s=5))
            assert stats.phase == SPARSE and stats.phase_epoch == 1
        if switch_reply is not None and m.switched and m.test_success >= 0.9:
            break
    sub.undeclare()
    summary = [(m.epoch, m.env_steps, round(m.test_success, 2), m.phase) for m in seen]
    assert switch_reply is not None, f"never reached epoch {SWITCH_AFTER_EPOCH}: {summary}\n{learner.log()[-3000:]}"
    after = [m for m in seen if m.switched]
    assert after and max(m.test_success for m in after) >= 0.9, f"no >= 0.9 after the switch: {summary}"
    assert all(m.phase == DENSE for m in seen if not m.switched) and all(m.phase == SPARSE for m in after)
    assert seen[-1].env_steps <= MAX_EPOCHS * EPISODES_PER_EPOCH * 50 + 2000
    print(f"\nepochs (epoch, env_steps, test_success, phase): {summary}")

    assert learner.terminate() == 0
    # Per-epoch logs: one CSV row per epoch, TensorBoard events, updates flowing, the wait share measured.
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    # (SIGTERM may land in one more epoch's evaluation; that row is written too.)
    assert [int(r["epoch"]) for r in rows][: len(seen)] == [m.epoch for m in seen]
    assert all(int(r["updates"]) > 0 for r in rows[1:]) and all(0.0 <= float(r["wait_share"]) <= 1.0 for r in rows)
    assert any(not math.isnan(float(r["test_success"])) for r in rows)
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    assert (out / "checkpoint.pt").is_file()
