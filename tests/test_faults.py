"""Crashes during a real run: replay, learner and actor processes training FetchReach together,
with kill -9 of an actor worker, of the recording replay (restarted with --load) and of the
learner (restarted with --resume). A subscriber on the weights key watches every version.

What must hold (docs/design.md §5 and §7, docs/reliability.md): the dead part comes back and the
rest carries on; nothing stored is partial or corrupt; the reloaded buffer holds everything but
the last moments; no episode is stored twice; a switched run stays switched without a second
reset; weights versions only ever increase.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.bus import actor_status, control, replay_stats, wait_for_queryable
from support.processes import ServiceProcess, wait_until

from d2sr.core import codec
from d2sr.core.episode_log import read_episodes
from d2sr.core.keys import Keys
from d2sr.core.methods import SPARSE
from d2sr.core.transport import TransportError, subscribe
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ActorStatus, PolicyWeights

pytestmark = pytest.mark.slow  # runs that train, are killed and resume

ENV = "FetchReach-v4"
T, OBS, GOAL, ACT = 50, 10, 3, 4
REPLAY_ARGS = ("--env", ENV, "--method", "d2sr", "--no-rate-limit", "--min-size-to-sample", "200")
LEARNER_ARGS = (
    *("--env", ENV, "--profile", "cpu", "--hidden-sizes", "32", "32", "--batch-size", "64"),
    *("--switch-epoch", "0", "--episodes-per-epoch", "10", "--eval-episodes", "2", "--eval-timeout-s", "5"),
)


class WeightsWatch:
    """Every PolicyWeights version put on the weights key, in arrival order."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self._lock = threading.Lock()
        self.seen: list[tuple[int, int, int]] = []  # (version, phase, resets)
        self._sub = subscribe(session, Keys(run).weights, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        w = codec.parse(PolicyWeights, sample.payload.to_bytes())
        with self._lock:
            self.seen.append((int(w.version), int(w.phase), int(w.resets)))

    def versions(self) -> list[int]:
        with self._lock:
            return [v for v, _, _ in self.seen]

    def last(self) -> tuple[int, int, int]:
        with self._lock:
            return self.seen[-1]


def status_or_none(session: zenoh.Session, run: str, actor_id: str) -> ActorStatus | None:
    """The worker's status, or None while it is not (yet) answering."""
    try:
        return actor_status(session, run, actor_id, timeout_s=2)
    except TransportError:
        return None


def logged(path: Path) -> list[Episode]:
    return [Episode.FromString(data) for _, data, _ in read_episodes(path)]


def logged_times(path: Path) -> list[tuple[Episode, int]]:
    return [(Episode.FromString(data), t) for _, data, t in read_episodes(path)]


def check_whole(episodes: list[Episode]) -> None:
    """Every logged episode decodes with the run's exact shapes, finite, success 0/1."""
    for ep in episodes:
        assert ep.env_id == ENV
        for name, shape in (
            ("observation", (T + 1, OBS)),
            ("achieved_goal", (T + 1, GOAL)),
            ("desired_goal", (T, GOAL)),
            ("action", (T, ACT)),
            ("is_success", (T,)),
        ):
            arr = codec.decode(getattr(ep, name), name, dtype=np.float32, shape=shape, finite=True)
            if name == "is_success":
                assert np.isin(arr, (0.0, 1.0)).all()


def updates(session: zenoh.Session, run: str) -> int:
    return control(session, run, "status").updates


def test_actor_kill9_then_replay_kill9_and_reload_during_a_run(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    log_path = tmp_path / "episodes.mcap"
    replay = service("d2sr.replay.main", "--run", run_name, *REPLAY_ARGS, "--record", str(log_path), *connect_args)
    replay.wait_for_log("replay ready", 60)
    watch = WeightsWatch(hub, run_name)
    learner = service(
        "d2sr.learner.main", "--run", run_name, *LEARNER_ARGS, "--out-dir", str(tmp_path / "run"), *connect_args
    )
    actor = service(
        "d2sr.actor.main",
        *("--run", run_name, "--env", ENV, "--n", "2", "--id-prefix", "f", "--max-restart-backoff-s", "2"),
        *connect_args,
    )
    learner.wait_for_log("learner ready", 90)
    actor.wait_for_log("actor ready", 60)
    pids = [int(p) for p in re.search(r"pids=([\d,]+)", actor.log()).group(1).split(",")]  # type: ignore[union-attr]
    wait_for_queryable(hub, Keys(run_name).control)  # "ready" is logged before the hub can route to it
    wait_until(lambda: updates(hub, run_name) > 20, 90, "training on the actors' episodes")

    # 1. kill -9 of a worker mid-episode.
    os.kill(pids[1], signal.SIGKILL)
    line = wait_until(
        lambda: re.search(r"worker f-1 started: pid (\d+), restarts 1", actor.log()), 30, "the worker respawned"
    )
    assert int(line.group(1)) != pids[1]  # type: ignore[union-attr]
    # Back: the new worker has its env and session and serves again.
    wait_until(
        lambda: re.search(r"worker f-1 ready: slot 1, pid \d+, restarts 1", actor.log()), 60, "the worker back (ready)"
    )
    before = updates(hub, run_name)
    wait_until(
        lambda: (s := status_or_none(hub, run_name, "f-1")) is not None and s.restarts == 1 and s.episodes > 0,
        60,
        "f-1 collecting again",
    )
    wait_until(lambda: updates(hub, run_name) > before + 20, 60, "training going on after the worker's death")
    s = replay_stats(hub, run_name)
    assert dict(s.rejected) == {}, "a partial episode of the killed worker reached the replay"

    # 2. kill -9 of the recording replay; restart it with --load.
    safe, t_safe = replay_stats(hub, run_name).inserted_episodes, time.time()
    # Flushed within 0.5 s on the replay's tick, later on a loaded machine: wait for them on disk.
    wait_until(lambda: len(logged(log_path)) >= safe, 30, f"{safe} episodes in {log_path.name}", interval_s=0.2)
    at_kill, t_kill = replay_stats(hub, run_name).inserted_episodes, time.time()
    replay.kill()
    time.sleep(2.0)
    status = control(hub, run_name, "status")  # the learner waits, answering, without crashing
    assert learner.alive() and status.ok
    wait_until(lambda: "no replay alive" in actor.log(), 10, "the actors to wait for a replay")
    reloaded = service(
        "d2sr.replay.main",
        *("--run", run_name, *REPLAY_ARGS, "--load", str(log_path), "--record", str(log_path)),
        *connect_args,
    )
    reloaded.wait_for_log("replay ready", 60)
    loaded = int(re.search(r"loaded (\d+) of", reloaded.log()).group(1))  # type: ignore[union-attr]
    in_file = [(e.actor_id, e.episode_index, round(t / 1e9 % 100, 2)) for e, t in logged_times(log_path)]
    assert safe <= loaded <= at_kill + 2, (safe, loaded, at_kill, t_safe % 100, t_kill % 100, in_file)
    after = updates(hub, run_name)
    wait_until(lambda: updates(hub, run_name) > after + 20, 90, "the learner training on the reloaded replay")
    wait_until(lambda: replay_stats(hub, run_name).inserted_episodes > loaded + 4, 60, "actors feeding the new replay")
    s = replay_stats(hub, run_name)
    assert dict(s.rejected) == {} and s.episodes == s.inserted_episodes  # capacity not reached: nothing evicted
    print(f"replay kill -9: {safe} flushed, {at_kill} inserted at the kill, {loaded} reloaded")

    # Nothing stored twice, nothing partial: both logs, every episode whole, (actor, index, seed) unique.
    for proc in (actor, learner, reloaded):
        assert proc.terminate() == 0
    second = log_path.with_name("episodes-1.mcap")
    first_eps, second_eps = logged(log_path), logged(second)
    assert len(first_eps) == loaded
    check_whole(first_eps + second_eps)
    ids = [(e.actor_id, e.episode_index, e.seed) for e in first_eps + second_eps]
    assert len(ids) == len(set(ids)), "an episode was stored twice"
    assert len(second_eps) >= s.inserted_episodes - loaded
    restarted = [e for e in first_eps + second_eps if e.actor_id == "f-1"]
    assert len({e.seed for e in restarted}) == len(restarted)  # the respawned worker did not replay its seeds
    assert "Traceback" not in learner.log_path.read_text() + actor.log_path.read_text()
    versions = watch.versions()
    assert len(versions) > 2 and versions == sorted(set(versions)), "weights versions went back or repeated"


def test_learner_kill9_then_resume_stays_switched_without_a_second_reset(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    replay = service("d2sr.replay.main", "--run", run_name, *REPLAY_ARGS, *connect_args)
    replay.wait_for_log("replay ready", 60)
    watch = WeightsWatch(hub, run_name)
    learner = service("d2sr.learner.main", "--run", run_name, *LEARNER_ARGS, "--out-dir", str(out), *connect_args)
    actor = service(
        "d2sr.actor.main", *("--run", run_name, "--env", ENV, "--n", "1", "--id-prefix", "g"), *connect_args
    )
    learner.wait_for_log("learner ready", 90)
    wait_for_queryable(hub, Keys(run_name).control)  # "ready" is logged before the hub can route to it
    wait_until(lambda: control(hub, run_name, "status").epoch >= 1, 120, "a first epoch (and its checkpoint)")
    reply = control(hub, run_name, "switch")
    assert reply.ok and reply.reset_done and reply.phase == SPARSE
    wait_until(lambda: control(hub, run_name, "status").updates > reply.updates + 50, 60, "training after the switch")
    wait_until(lambda: watch.last()[1] == SPARSE, 10, "sparse weights")
    at_kill = control(hub, run_name, "status")
    learner.kill()
    phase_epoch = replay_stats(hub, run_name).phase_epoch
    killed_versions = watch.versions()

    resumed = service(
        "d2sr.learner.main", "--run", run_name, *LEARNER_ARGS, "--out-dir", str(out), "--resume", *connect_args
    )
    resumed.wait_for_log("learner ready", 90)
    wait_for_queryable(hub, Keys(run_name).control)  # the new learner's queryable, once the hub knows it
    assert "(resumed)" in resumed.log()
    status = control(hub, run_name, "status")
    assert status.ok and status.switched and status.phase == SPARSE and status.reset_done
    assert status.updates >= reply.updates and status.epoch >= 1  # from the checkpoint, not from zero
    assert status.updates <= at_kill.updates
    again = control(hub, run_name, "switch")
    assert not again.ok and "already switched" in again.message
    wait_until(lambda: control(hub, run_name, "status").updates > status.updates + 20, 60, "training after the resume")
    s = replay_stats(hub, run_name)
    assert s.phase == SPARSE and s.phase_epoch == phase_epoch  # stored rewards already sparse: no relabel
    versions = watch.versions()
    assert versions == sorted(set(versions)), "weights versions went back or repeated"
    assert versions[-1] > killed_versions[-1]
    assert all(resets == 1 for _, phase, resets in watch.seen if phase == SPARSE)  # never reset a second time
    assert "resumed a switched run" in resumed.log() and "switched to sparse" not in resumed.log()
    print(
        f"\nlearner kill -9 at {at_kill.updates} updates (epoch {at_kill.epoch}); resumed at {status.updates} "
        f"(epoch {status.epoch}); weights v{killed_versions[-1]} -> v{versions[-1]}"
    )
    for proc in (actor, resumed, replay):
        assert proc.terminate() == 0
