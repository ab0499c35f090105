"""The learner as a real process over Zenoh on loopback, with a real replay process: the switch
command and its acknowledgement, the replay's phase change, refusals (second switch,
non-switching method, method/reward mismatch), waiting for the replay, checkpoint + resume,
and the weights broadcast around the reset (normaliser kept, actor fresh)."""

from __future__ import annotations

import csv
import math
import queue
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.bus import control, replay_stats, wait_for_queryable
from support.data import random_episode
from support.processes import ServiceProcess, wait_until

from d2sr.core import atomic_file, codec
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.transport import fetch_latest, query_one, reliable_publisher, subscribe
from d2sr.v1.learner_pb2 import LearnerMetrics, PolicyWeights

pytestmark = pytest.mark.slow  # each test trains a learner process against a replay

ENV = "FetchReach-v4"
SMALL = ["--hidden-sizes", "32", "32", "--batch-size", "64"]


# "ready" in a service's log does not mean the hub can reach it yet: its queryables' declarations
# arrive a moment later (up to 0.2 s measured on a loaded 2-core machine), and a query sent before
# matches nothing and ends at once, unanswered. So a start waits until the hub routes to it.


def start_replay(
    service: Callable[..., ServiceProcess],
    run: str,
    connect: list[str],
    method: str = "d2sr",
    *extra: str,
    hub: zenoh.Session,
) -> ServiceProcess:
    proc = service("d2sr.replay.main", "--run", run, "--env", ENV, "--method", method, *connect, *extra)
    proc.wait_for_log("replay ready", 60)
    wait_for_queryable(hub, Keys(run).replay_stats)
    return proc


def wait_for_learner(proc: ServiceProcess, hub: zenoh.Session, run: str, timeout_s: float = 90.0) -> None:
    """Until the learner says it is ready and the hub routes control queries to it."""
    proc.wait_for_log("learner ready", timeout_s)
    wait_for_queryable(hub, Keys(run).control)


def start_learner(
    service: Callable[..., ServiceProcess],
    run: str,
    connect: list[str],
    out: Path,
    *extra: str,
    hub: zenoh.Session,
    wait: bool = True,
) -> ServiceProcess:
    proc = service(
        "d2sr.learner.main",
        "--run",
        run,
        "--env",
        ENV,
        "--profile",
        "cpu",
        "--out-dir",
        str(out),
        *SMALL,
        *connect,
        *extra,
    )
    if wait:
        wait_for_learner(proc, hub, run)
    return proc


def metrics_queue(hub: zenoh.Session, run: str) -> tuple[queue.Queue[LearnerMetrics], zenoh.Subscriber]:
    """The learner's LearnerMetrics as they arrive on the bus, and the subscriber to undeclare."""
    got: queue.Queue[LearnerMetrics] = queue.Queue()
    sub = subscribe(hub, Keys(run).metrics, lambda s: got.put(codec.parse(LearnerMetrics, s.payload.to_bytes())))
    return got, sub


def latest_weights(session: zenoh.Session, run: str) -> PolicyWeights:
    payload = wait_until(lambda: fetch_latest(session, Keys(run).weights), 10, "the learner's weights")
    return codec.parse(PolicyWeights, payload)  # type: ignore[arg-type]


def test_a_service_just_declared_is_queried_only_once_the_hub_routes_to_it(
    hub: zenoh.Session, peer: Callable[[], zenoh.Session], run_name: str
) -> None:
    # What start_learner and start_replay guard against: a service declares its queryable and
    # says it is ready, but the hub learns of the declaration a moment later. A query sent in
    # between matches nothing and ends at once with no reply, which query_one reports as "no
    # answer within 30 s" (how the replay-restart test failed, its learner idle and answering).
    # Without wait_for_queryable a query right after the declaration went unanswered in about
    # one round in three on a 2-core machine, so 40 rounds fail.
    service_session = peer()
    for i in range(40):
        key = f"d2sr/{run_name}/probe{i}"
        queryable = service_session.declare_queryable(key, lambda q: q.reply(q.key_expr, b"ok"), complete=True)
        wait_for_queryable(hub, key, 10)
        assert query_one(hub, key, timeout_s=10) == b"ok", i
        queryable.undeclare()


def test_switch_is_acknowledged_changes_the_replay_phase_and_survives_resume(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    replay = start_replay(service, run_name, connect_args, hub=hub)
    learner = start_learner(service, run_name, connect_args, out, "--switch-epoch", "0", hub=hub)

    status = control(hub, run_name, "status")
    assert status.ok and status.phase == DENSE and not status.switched and not status.reset_done
    assert status.method == "d2sr" and status.env_id == ENV and math.isnan(status.test_success)
    before = latest_weights(hub, run_name)
    assert before.run == run_name and before.phase == DENSE and before.resets == 0 and before.version >= 1
    assert replay_stats(hub, run_name).phase == DENSE

    reply = control(hub, run_name, "switch")
    assert reply.ok, reply.message
    assert reply.phase == SPARSE and reply.reset_done and reply.switched
    stats = replay_stats(hub, run_name)
    assert stats.phase == SPARSE and stats.phase_epoch == 1
    after = latest_weights(hub, run_name)
    assert after.phase == SPARSE and after.resets == 1 and after.version > before.version
    assert [t.tensor.data for t in after.actor] != [t.tensor.data for t in before.actor]  # reset: fresh actor

    again = control(hub, run_name, "switch")
    assert not again.ok and "already switched" in again.message and not again.reset_done
    assert replay_stats(hub, run_name).phase_epoch == 1  # nothing changed at the replay
    unknown = control(hub, run_name, "jump")
    assert not unknown.ok and "unknown command" in unknown.message
    garbage = control(hub, run_name, b"\xff\xff\xff\xff")
    assert not garbage.ok and "unparsable" in garbage.message

    assert learner.terminate() == 0
    assert (out / "checkpoint.pt").is_file()
    cut_short = atomic_file.temporary_path(out / "checkpoint.pt", learner.pid)  # as a kill -9 mid-write leaves it
    cut_short.write_bytes(b"half a checkpoint")
    # A fresh replay comes back dense; the resumed learner tells it the run's phase again.
    assert replay.terminate() == 0
    replay = start_replay(service, run_name, connect_args, hub=hub)
    assert replay_stats(hub, run_name).phase == DENSE
    resumed = start_learner(service, run_name, connect_args, out, "--switch-epoch", "0", "--resume", hub=hub)
    assert "(resumed)" in resumed.log()
    assert not cut_short.exists() and f"removed {cut_short.name}" in resumed.log()
    assert replay_stats(hub, run_name).phase == SPARSE
    status = control(hub, run_name, "status")
    assert status.ok and status.switched and status.phase == SPARSE and status.reset_done
    weights = latest_weights(hub, run_name)
    assert weights.version > after.version and weights.phase == SPARSE and weights.resets == 1
    assert [t.tensor.data for t in weights.actor] == [t.tensor.data for t in after.actor]  # no second reset
    third = control(hub, run_name, "switch")
    assert not third.ok and "already switched" in third.message
    assert resumed.terminate() == 0


def test_non_switching_method_refuses_and_learner_waits_for_its_replay(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    learner = start_learner(service, run_name, connect_args, tmp_path / "run", "--method", "dense", hub=hub, wait=False)
    learner.wait_for_log("waiting for a replay", 60)
    start_replay(service, run_name, connect_args, "dense", hub=hub)
    wait_for_learner(learner, hub, run_name, 60)
    reply = control(hub, run_name, "switch")
    assert not reply.ok and "never switches" in reply.message and reply.phase == DENSE and not reply.switched
    assert replay_stats(hub, run_name).phase == DENSE and replay_stats(hub, run_name).phase_epoch == 0
    assert learner.terminate() == 0


def test_mismatched_method_or_reward_and_missing_checkpoint_are_refused(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    missing = start_learner(service, run_name, connect_args, tmp_path / "none", "--resume", hub=hub, wait=False)
    assert missing.proc.wait(60) == 2
    assert "no checkpoint" in missing.log()

    start_replay(service, run_name, connect_args, "d2s", hub=hub)
    wrong_method = start_learner(
        service, run_name, connect_args, tmp_path / "a", "--method", "d2sr", hub=hub, wait=False
    )
    wrong_reward = start_learner(
        service, run_name, connect_args, tmp_path / "b", "--method", "d2s", "--dense-reward", "r1", hub=hub, wait=False
    )
    assert wrong_method.proc.wait(60) == 2
    assert "method='d2s'" in wrong_method.log() and "refusing to start" in wrong_method.log()
    assert wrong_reward.proc.wait(60) == 2
    assert "dense_reward='r3'" in wrong_reward.log()


def publish_episodes(
    session: zenoh.Session, run: str, n: int, rng: np.random.Generator, *, reached: int = 0, start: int = 0
) -> None:
    """`n` random episodes from actor svc-0, numbered from `start`; the first `reached` of them end
    at the goal (is_success 1 at the last step)."""
    publisher = reliable_publisher(session, Keys(run).episodes("svc-0"))
    wait_until(lambda: publisher.matching_status.matching, 20, "the replay's episode subscriber")
    for i in range(n):
        episode = random_episode(rng, ENV, "svc-0", start + i)
        if i < reached:
            success = np.zeros(env_spec(ENV).episode_steps, np.float32)
            success[-1] = 1.0
            codec.encode(success, episode.is_success)
        publisher.put(episode.SerializeToString())
    publisher.undeclare()


def test_learner_survives_a_replay_restart_and_restores_its_phase(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    rng = np.random.default_rng(0)
    replay_args = ("--no-rate-limit", "--min-size-to-sample", "100")
    replay = start_replay(service, run_name, connect_args, "d2sr", *replay_args, hub=hub)
    learner = start_learner(service, run_name, connect_args, tmp_path / "run", "--switch-epoch", "0", hub=hub)
    publish_episodes(hub, run_name, 4, rng)
    wait_until(lambda: control(hub, run_name, "status").updates > 0, 30, "updates on the replay's batches")
    assert control(hub, run_name, "switch").ok
    replay.kill()  # kill -9: the learner must neither crash nor stop answering
    time.sleep(1.0)
    status = control(hub, run_name, "status")
    assert learner.alive() and status.ok and status.switched
    updates_before = status.updates

    replay = start_replay(
        service, run_name, connect_args, "d2sr", *replay_args, hub=hub
    )  # back in its initial phase: dense
    publish_episodes(hub, run_name, 4, rng)
    wait_until(lambda: replay_stats(hub, run_name).phase == SPARSE, 30, "the learner re-asserting the sparse phase")
    wait_until(
        lambda: control(hub, run_name, "status").updates > updates_before + 5, 30, "updates on the new replay's batches"
    )
    assert "setting its phase to sparse again" in learner.log()
    assert learner.terminate() == 0


def test_automatic_switch_then_finish_after_the_epochs_with_logs_and_no_actor(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    got, sub = metrics_queue(hub, run_name)
    start_replay(service, run_name, connect_args, "d2sr", "--no-rate-limit", "--min-size-to-sample", "100", hub=hub)
    out = tmp_path / "run"
    learner = start_learner(
        service,
        run_name,
        connect_args,
        out,
        *("--epochs", "2", "--episodes-per-epoch", "3", "--eval-timeout-s", "2", "--switch-epoch", "1"),
        hub=hub,
    )
    # The replay's minimum size, 100 transitions, is 2 episodes of prefill before epoch 1's 3:
    # owed no updates, they end no epoch (with 3-episode epochs they once ended epoch 1 untrained).
    publish_episodes(hub, run_name, 2, np.random.default_rng(2))
    publish_episodes(hub, run_name, 3, np.random.default_rng(0), start=2)
    first = got.get(timeout=30)
    wait_until(lambda: replay_stats(hub, run_name).phase == SPARSE, 30, "the automatic switch at the start of epoch 1")
    publish_episodes(hub, run_name, 3, np.random.default_rng(1), start=5)
    second = got.get(timeout=30)
    assert learner.proc.wait(30) == 0  # done after its epochs, on its own
    sub.undeclare()
    assert (first.epoch, first.episodes, first.env_steps) == (1, 5, 250)
    assert (second.epoch, second.episodes, second.env_steps) == (2, 8, 400)
    assert "prefill: the replay's first 2 episodes" in learner.log()
    assert second.updates > first.updates > 0 and second.method == "d2sr" and second.run == run_name
    assert (first.phase, first.switched, second.phase, second.switched) == (DENSE, False, SPARSE, True)
    assert "switch epoch 1 reached" in learner.log()
    assert math.isnan(second.test_success)  # no actor alive: recorded as NaN, the run goes on
    assert "no actor alive" in learner.log() and "finished 2 epochs" in learner.log()
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["epoch"], r["phase"], r["switched"]) for r in rows] == [("1", "dense", "0"), ("2", "sparse", "1")]
    assert any((out / "tb").iterdir()) and (out / "checkpoint.pt").is_file()


def test_the_samples_trigger_switches_on_the_replays_counts_which_metrics_show_per_epoch(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    """Episodes published by hand, so the counts are known: 1 goal-reaching episode in epoch 1
    (below N = 2), 2 in epoch 2 (3 in all): the switch comes at the end of epoch 2, by samples."""
    got, sub = metrics_queue(hub, run_name)
    start_replay(service, run_name, connect_args, "d2sr", "--no-rate-limit", "--min-size-to-sample", "100", hub=hub)
    out = tmp_path / "run"
    trigger = ("--switch-trigger", "samples", "--switch-samples", "2", "--switch-samples-kind", "reached")
    learner = start_learner(
        service,
        run_name,
        connect_args,
        out,
        *("--epochs", "3", "--episodes-per-epoch", "3", "--eval-timeout-s", "1", "--switch-epoch", "10", *trigger),
        hub=hub,
    )
    rng = np.random.default_rng(3)
    seen = []
    publish_episodes(hub, run_name, 2, rng)  # the prefill to the replay's minimum size, before epoch 1
    for epoch, reached in enumerate((1, 2, 0)):
        publish_episodes(hub, run_name, 3, rng, reached=reached, start=2 + 3 * epoch)
        seen.append(got.get(timeout=30))
    assert learner.proc.wait(30) == 0
    sub.undeclare()
    assert [(m.reached_episodes, m.epoch_reached, m.HasField("moved_episodes")) for m in seen] == [
        (1, 1, False),
        (3, 2, False),
        (3, 0, False),
    ]
    assert [m.trigger for m in seen] == ["", "switch: the dense phase stored 3 episodes that reached the goal "
                                         "(--switch-samples 2)", ""]  # fmt: skip
    assert replay_stats(hub, run_name).phase == SPARSE
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["reached_episodes"], r["epoch_reached"], r["moved_episodes"]) for r in rows] == [
        ("1", "1", ""),
        ("3", "2", ""),
        ("3", "0", ""),
    ]


def test_the_broadcasts_around_the_reset_keep_the_normaliser_and_change_the_actor(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    # The switch publishes the dense phase's last weights right before the reset, then the
    # reset's: adjacent broadcasts with no update between them, so any change to the
    # normaliser statistics across them is the switch's doing.
    got: queue.Queue[PolicyWeights] = queue.Queue()
    sub = subscribe(hub, Keys(run_name).weights, lambda s: got.put(codec.parse(PolicyWeights, s.payload.to_bytes())))
    start_replay(service, run_name, connect_args, "d2sr", "--no-rate-limit", "--min-size-to-sample", "100", hub=hub)
    learner = start_learner(
        service,
        run_name,
        connect_args,
        tmp_path / "run",
        *("--episodes-per-epoch", "4", "--eval-episodes", "1", "--eval-timeout-s", "10", "--switch-epoch", "2"),
        hub=hub,
    )
    actor = service("d2sr.actor.main", "--run", run_name, "--env", ENV, *connect_args, "--n", "1", "--id-prefix", "sw")
    actor.wait_for_log("actor ready", 60)
    seen: list[PolicyWeights] = []
    deadline = time.monotonic() + 60
    while not any(w.phase == SPARSE for w in seen):
        assert time.monotonic() < deadline, f"no sparse weights within 60 s:\n{learner.log()[-3000:]}"
        try:
            seen.append(got.get(timeout=1.0))
        except queue.Empty:
            assert learner.alive() and actor.alive(), learner.log()[-3000:]
    sub.undeclare()
    assert "switch epoch 2 reached" in learner.log()

    last_dense = max((w for w in seen if w.phase == DENSE), key=lambda w: w.version)
    first_sparse = min((w for w in seen if w.phase == SPARSE), key=lambda w: w.version)
    assert first_sparse.version == last_dense.version + 1 and first_sparse.updates == last_dense.updates > 0
    assert (last_dense.resets, first_sparse.resets) == (0, 1)
    for name in ("observation_normalizer", "goal_normalizer"):
        before, after = getattr(last_dense, name), getattr(first_sparse, name)
        assert before.count > 0 and after.count == before.count, name
        for stat in ("mean", "std"):
            was, now = (codec.decode(getattr(s, stat), f"{name}.{stat}", dtype=np.float32) for s in (before, after))
            assert np.array_equal(was, now), (name, stat)
        assert before == after, name  # every field, clip included
    assert [t.tensor.data for t in first_sparse.actor] != [t.tensor.data for t in last_dense.actor]  # the reset
