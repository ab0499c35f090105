"""The replay as a real process over Zenoh on loopback: episodes from a publisher in another
process, sampling, phases, the rate limiter on both sides, MCAP record -> kill -9 -> load,
and bad input of every class."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.bus import publish_from_process, replay_stats, wait_for_queryable
from support.data import coded_arrays, make_episode, random_arrays
from support.hostile import bad_inputs
from support.oracles import check_her_batch, decode_batch, independent_reward
from support.processes import ServiceProcess, wait_until

from d2sr.core.episode_log import PLUGINS_METADATA, read_episodes, read_metadata
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, METHODS, SPARSE
from d2sr.core.transport import TransportError, query_one, reliable_publisher
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.replay_pb2 import FlowControl, ReplayStats, SampleBatch, SampleRequest, SetPhase, Warmup


def start_replay(
    service: Callable[..., ServiceProcess], connect_args: list[str], run: str, *args: str
) -> ServiceProcess:
    return service("d2sr.replay.main", "--run", run, *connect_args, *args)


def sample(
    session: zenoh.Session, run: str, size: int, timeout_s: float = 10.0, *, start: int = 0, trained: int = 0
) -> SampleBatch:
    """One batch; `start` and `trained`: the learner start asking and its updates at the ratio."""
    payload = SampleRequest(batch_size=size, learner_start=start, ratio_updates=trained).SerializeToString()
    return SampleBatch.FromString(query_one(session, Keys(run).replay_sample, payload, timeout_s=timeout_s))


def set_phase(session: zenoh.Session, run: str, phase: int, recompute: bool) -> ReplayStats:
    payload = SetPhase(phase=phase, recompute=recompute).SerializeToString()
    return ReplayStats.FromString(query_one(session, Keys(run).replay_phase, payload))


def wait_inserted(session: zenoh.Session, run: str, episodes: int, timeout_s: float = 20.0) -> ReplayStats:
    return wait_until(
        lambda: (s := replay_stats(session, run)).inserted_episodes >= episodes and s,
        timeout_s,
        f"{episodes} episodes inserted in run {run}",
        interval_s=0.1,
    )


DENSE_OF = {"dense": "r1", "sparse": "r2", "d2s": "r3", "d2s-recompute": "r4", "d2s-reset": "r1", "d2sr": "r2"}


def test_every_method_rewards_each_phase_as_its_table_says(
    service: Callable[..., ServiceProcess],
    connect_args: list[str],
    hub: zenoh.Session,
    endpoint: str,
    run_name: str,
    tmp_path: Path,
) -> None:
    runs = {m: f"{run_name}-{m}" for m in METHODS}
    procs = [
        start_replay(
            service,
            connect_args,
            runs[m],
            "--method",
            m,
            "--dense-reward",
            DENSE_OF[m],
            "--env",
            "FetchPush-v4",
            "--no-rate-limit",
            "--min-size-to-sample",
            "0",
        )
        for m in METHODS
    ]
    for proc in procs:
        proc.wait_for_log("replay ready")
    rng = np.random.default_rng(11)

    def episodes(marker: float, base: int) -> list[tuple[str, bytes]]:
        return [
            (
                Keys(run).episodes(f"p-{i % 2}"),
                make_episode(
                    random_arrays(rng, marker=marker), actor_id=f"p-{i % 2}", index=base + i
                ).SerializeToString(),
            )
            for run in runs.values()
            for i in range(4)
        ]

    publish_from_process(tmp_path, endpoint, episodes(0.0, 0))
    for m, run in runs.items():
        wait_inserted(hub, run, 4)
        b = sample(hub, run, 2048)
        phase = METHODS[m].initial_phase
        assert b.phase == phase and b.phase_epoch == 0 and b.inserted_episodes == 4
        arr = decode_batch(b)
        name = DENSE_OF[m] if phase == DENSE else "sparse"
        want = independent_reward(name, arr["next_observation"][:, :3], arr["next_achieved_goal"], arr["goal"], True)
        np.testing.assert_allclose(arr["reward"], want, rtol=1e-5, atol=1e-5, err_msg=m)

    # The switch: switching methods go sparse (recomputing or not); the others refuse it.
    for m, run in runs.items():
        spec = METHODS[m]
        if spec.switches:
            stats = set_phase(hub, run, SPARSE, spec.recompute)
            assert stats.phase == SPARSE and stats.phase_epoch == 1
        else:
            other = SPARSE if spec.initial_phase == DENSE else DENSE
            with pytest.raises(TransportError, match="refused"):
                set_phase(hub, run, other, True)
            assert set_phase(hub, run, spec.initial_phase, False).phase_epoch == 0
    publish_from_process(tmp_path, endpoint, episodes(1.0, 100))
    for m, run in runs.items():
        spec = METHODS[m]
        wait_inserted(hub, run, 8)
        b = sample(hub, run, 4096)
        arr = decode_batch(b)
        old = arr["next_observation"][:, 3] == 0.0
        assert 0.3 < old.mean() < 0.7
        args = (arr["next_observation"][:, :3], arr["next_achieved_goal"], arr["goal"], True)
        dense, sparse = independent_reward(DENSE_OF[m], *args), independent_reward("sparse", *args)
        if not spec.switches:
            want = dense if spec.initial_phase == DENSE else sparse
        elif spec.recompute:  # D2SR, D2S+Sparse Reward: every transition sparse now
            want = sparse
        else:  # D2S, D2S+Reset Net: old episodes keep the dense reward
            want = np.where(old, dense, sparse)
        np.testing.assert_allclose(arr["reward"], want, rtol=1e-5, atol=1e-5, err_msg=m)
        assert b.phase == (SPARSE if spec.switches else spec.initial_phase)
        assert b.phase_epoch == (1 if spec.switches else 0)


def test_her_statistics_and_every_bad_input_over_zenoh(
    service: Callable[..., ServiceProcess],
    connect_args: list[str],
    hub: zenoh.Session,
    endpoint: str,
    run_name: str,
    tmp_path: Path,
) -> None:
    proc = start_replay(
        service,
        connect_args,
        run_name,
        "--env",
        "FetchPush-v4",
        "--no-rate-limit",
        "--min-size-to-sample",
        "0",
        "--max-payload-bytes",
        "200000",
        "--max-batch-size",
        "4096",
    )
    proc.wait_for_log("replay ready")
    keys = Keys(run_name)
    items = [(keys.episodes("a-0"), make_episode(coded_arrays(e), index=e).SerializeToString()) for e in range(10)]
    bad = bad_inputs()
    items += [(keys.episodes(actor), payload) for _, actor, payload in bad]
    items.append((keys.episodes("a-0"), make_episode(coded_arrays(10), index=10).SerializeToString()))
    publish_from_process(tmp_path, endpoint, items)
    stats = wait_until(
        lambda: (
            (s := replay_stats(hub, run_name)).inserted_episodes == 11 and sum(s.rejected.values()) >= len(bad) and s
        ),
        20,
        "all episodes handled",
    )
    expected: dict[str, int] = {}
    for reason, _, _ in bad:
        expected[reason] = expected.get(reason, 0) + 1
    assert dict(stats.rejected) == expected
    assert stats.episodes == 11 and stats.env_id == "FetchPush-v4"

    relabeled = 0
    total = 0
    for _ in range(5):
        arr = decode_batch(sample(hub, run_name, 4096))
        check_her_batch(arr, 50, 4)
        relabeled += int(arr["relabeled"].sum())
        total += len(arr["relabeled"])
    assert abs(relabeled / total - 0.8) < 0.02

    # Hostile sample and phase requests: an error reply each, counted; the service lives on.
    hostile = [
        (keys.replay_sample, SampleRequest(batch_size=0).SerializeToString(), "bad_batch_size"),
        (keys.replay_sample, SampleRequest(batch_size=4097).SerializeToString(), "bad_batch_size"),
        (keys.replay_sample, b"\xff\xff\xff", "unparsable"),
        (keys.replay_sample, b"\x08" * 5000, "oversized"),
        (keys.replay_phase, SetPhase(phase=0).SerializeToString(), "bad_phase"),
        (keys.replay_phase, b"\xff\xfe", "unparsable"),
        (keys.replay_warmup, Warmup(updates=10_000_001).SerializeToString(), "too_many"),
        (keys.replay_warmup, b"\xff\xfe", "unparsable"),
    ]
    for key, payload, reason in hostile:
        with pytest.raises(TransportError, match=reason):
            query_one(hub, key, payload, timeout_s=5.0)
    stats = replay_stats(hub, run_name)
    for reason, count in {
        "sample_bad_batch_size": 2,
        "sample_unparsable": 1,
        "sample_oversized": 1,
        "phase_bad_phase": 1,
        "phase_unparsable": 1,
        "warmup_too_many": 1,
        "warmup_unparsable": 1,
    }.items():
        assert stats.rejected[reason] == count, reason
    assert stats.episodes == 11 and stats.warmup_left == 0 and proc.alive()
    assert "rejected (" in proc.log()


class FlowWatch:
    """The newest FlowControl the replay put, and every pause value seen."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self.latest: FlowControl | None = None
        self.seen: list[bool] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(Keys(run).replay_flow, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = FlowControl.FromString(sample.payload.to_bytes())
        with self._lock:
            self.latest = msg
            self.seen.append(msg.pause)

    def paused(self) -> bool | None:
        with self._lock:
            return None if self.latest is None else self.latest.pause


class HeldQuery:
    """A sample request in a background thread, so the test can see that it waits."""

    def __init__(self, session: zenoh.Session, run: str, size: int, start: int = 0) -> None:
        self.result: SampleBatch | Exception | None = None
        self._thread = threading.Thread(target=self._run, args=(session, run, size, start), daemon=True)
        self._thread.start()

    def _run(self, session: zenoh.Session, run: str, size: int, start: int) -> None:
        try:
            self.result = sample(session, run, size, timeout_s=25.0, start=start)
        except Exception as err:
            self.result = err

    def done(self) -> bool:
        return self.result is not None


def test_rate_limiter_holds_samples_and_pauses_actors(
    service: Callable[..., ServiceProcess], connect_args: list[str], hub: zenoh.Session, run_name: str
) -> None:
    # 4 updates an episode, min size 100 (2 episodes), error buffer 3 (>= (4 + 1)/2): offset 8,
    # diff in [5, 11], counted in batches whatever their size.
    proc = start_replay(
        service,
        connect_args,
        run_name,
        "--env",
        "FetchPush-v4",
        "--updates-per-episode",
        "4",
        "--min-size-to-sample",
        "100",
        "--error-buffer",
        "3",
        "--max-batch-size",
        "100",
    )
    proc.wait_for_log("replay ready")
    flow = FlowWatch(hub, run_name)
    keys = Keys(run_name)
    pub = reliable_publisher(hub, keys.episodes("h-0"))
    wait_until(lambda: pub.matching_status.matching, 10, "the replay's subscriber")
    rng = np.random.default_rng(2)

    def put(n: int) -> None:
        for _ in range(n):
            pub.put(make_episode(random_arrays(rng), actor_id="h-0").SerializeToString())

    wait_until(lambda: flow.paused() is False, 5, "a first FlowControl")
    held = HeldQuery(hub, run_name, 100)
    # Held once the replay counts it (the query's arrival is not timed), then long enough for sample_wait_s.
    wait_until(lambda: replay_stats(hub, run_name).sample_waits == 1, 10, "the sample request held")
    time.sleep(1.0)
    assert not held.done()  # below min size: the learner waits
    put(2)  # 100 stored, diff 8: released (diff 7 after it)
    wait_until(held.done, 10, "the held sample to be answered")
    assert isinstance(held.result, SampleBatch) and len(decode_batch(held.result)["reward"]) == 100
    put(1)  # diff 11: one more episode would overshoot -> pause
    wait_until(lambda: flow.paused() is True, 5, "pause")
    stats = replay_stats(hub, run_name)
    assert stats.inserts_paused and stats.insert_pauses == 1 and stats.sample_waits == 1 and stats.sample_wait_s > 0.5
    for size in (100, 10, 100, 1):
        sample(hub, run_name, size)  # diff 7 after four batches of any size: inserting fits again
    wait_until(lambda: flow.paused() is False, 5, "release of the pause")
    for _ in range(2):
        sample(hub, run_name, 100)  # diff 5: the next sample would go below min_diff
    held = HeldQuery(hub, run_name, 100)
    wait_until(lambda: replay_stats(hub, run_name).sample_waits == 2, 10, "the sample request held")
    assert not held.done()  # the learner is ahead: it waits
    put(1)
    wait_until(held.done, 10, "the held sample after an insert")
    assert isinstance(held.result, SampleBatch)
    stats = replay_stats(hub, run_name)
    assert (stats.sample_waits, stats.sampled_batches, stats.sampled_transitions) == (2, 8, 611)
    assert (stats.inserted_transitions, stats.updates_per_episode) == (200, 4.0)
    wait_until(lambda: flow.paused() is True, 5, "pause: that insert left no room for another")
    assert flow.seen.count(True) == 2
    # A warm-up grant: 12 batches beyond the ratio (diff 8 allows 2), actors paused until served.
    assert held.result.warmup_grant == 0  # no grant yet
    warmup = Warmup(updates=12, grant=3).SerializeToString()
    granted = ReplayStats.FromString(query_one(hub, keys.replay_warmup, warmup))
    assert granted.warmup_left == 12 and granted.inserts_paused
    for _ in range(12):
        served = sample(hub, run_name, 10)
        assert served.warmup and served.warmup_grant == 3  # each batch names the grant it came from
    assert flow.paused() is True  # warm-up batches leave the ratio where it stood: diff 8, no room
    after = sample(hub, run_name, 10)  # at the ratio again: diff 7, room for an episode
    assert not after.warmup and after.warmup_grant == 3  # grant 3 spent: what the learner lacks of it was lost
    wait_until(lambda: flow.paused() is False, 5, "collection resumes after the warm-up")
    stats = replay_stats(hub, run_name)
    assert (stats.warmup_batches, stats.warmup_left, stats.sampled_batches) == (12, 0, 21)
    pub.undeclare()
    assert proc.terminate() == 0


def test_a_new_learner_start_takes_over_the_count_and_drops_its_predecessors_held_query(
    service: Callable[..., ServiceProcess], connect_args: list[str], hub: zenoh.Session, run_name: str
) -> None:
    """Learner start 1 takes three batches, its fourth is held; it dies having trained one since
    its checkpoint. Start 2 asks with that count: the two batches lost are given back (diff 7),
    start 1's held query is answered with an error, not served, and start 2 is served at once."""
    proc = start_replay(
        service, connect_args, run_name, "--env", "FetchPush-v4", "--updates-per-episode", "4",
        "--min-size-to-sample", "100", "--error-buffer", "3", "--max-batch-size", "100",
    )  # fmt: skip
    proc.wait_for_log("replay ready")
    pub = reliable_publisher(hub, Keys(run_name).episodes("h-0"))
    wait_until(lambda: pub.matching_status.matching, 10, "the replay's subscriber")
    rng = np.random.default_rng(4)
    for _ in range(2):
        pub.put(make_episode(random_arrays(rng), actor_id="h-0").SerializeToString())
    wait_inserted(hub, run_name, 2)  # diff 8, min_diff 5
    for trained in range(3):
        sample(hub, run_name, 10, start=1, trained=trained)
    held = HeldQuery(hub, run_name, 10, start=1)
    wait_until(lambda: replay_stats(hub, run_name).sample_waits == 1, 10, "start 1's request held")
    assert replay_stats(hub, run_name).ratio_batches == 3
    sample(hub, run_name, 10, start=2, trained=1)
    wait_until(held.done, 10, "start 1's held request answered")
    assert isinstance(held.result, TransportError) and "superseded" in str(held.result)
    stats = replay_stats(hub, run_name)
    assert (stats.ratio_batches, stats.sampled_batches, stats.rejected["sample_superseded"]) == (2, 4, 1)
    pub.undeclare()
    assert proc.terminate() == 0


def test_refuses_deadlocking_rate_limiter_at_start(
    service: Callable[..., ServiceProcess], connect_args: list[str], run_name: str
) -> None:
    proc = start_replay(service, connect_args, run_name, "--updates-per-episode", "100", "--error-buffer", "10")
    assert proc.proc.wait(30) == 2
    assert "would deadlock" in proc.log()


def test_mcap_record_kill9_then_load(
    service: Callable[..., ServiceProcess], connect_args: list[str], hub: zenoh.Session, run_name: str, tmp_path: Path
) -> None:
    existing = tmp_path / "log.mcap"
    existing.write_bytes(b"someone else's file")
    common = ("--env", "FetchPush-v4", "--method", "d2s", "--no-rate-limit", "--min-size-to-sample", "0")
    first = start_replay(service, connect_args, run_name, *common, "--record", str(existing))
    first.wait_for_log("replay ready")
    keys = Keys(run_name)
    pub = reliable_publisher(hub, keys.episodes("m-0"))
    wait_until(lambda: pub.matching_status.matching, 10, "the replay's subscriber")
    rng = np.random.default_rng(8)
    for i in range(12):
        pub.put(make_episode(random_arrays(rng, marker=0.0), actor_id="m-0", index=i).SerializeToString())
    wait_inserted(hub, run_name, 12)
    set_phase(hub, run_name, SPARSE, False)  # D2S: the 12 keep their dense reward
    for i in range(12, 20):
        pub.put(make_episode(random_arrays(rng, marker=1.0), actor_id="m-0", index=i).SerializeToString())
    wait_inserted(hub, run_name, 20)
    time.sleep(1.5)  # past the flush interval: everything is on disk
    first.kill()
    pub.undeclare()
    recorded = tmp_path / "log-1.mcap"
    assert existing.read_bytes() == b"someone else's file"
    assert "recording to" in first.log() and str(recorded) in first.log()
    logged = [Episode.FromString(d) for _, d, _ in read_episodes(recorded)]
    assert [e.episode_index for e in logged] == list(range(20))
    assert [e.stored_phase for e in logged] == [DENSE] * 12 + [SPARSE] * 8

    second = start_replay(service, connect_args, run_name, *common, "--load", str(recorded))
    second.wait_for_log("replay ready")
    wait_for_queryable(hub, keys.replay_stats)  # "ready" is logged before the hub can route to it
    assert "stopped early" in second.log()  # no footer after kill -9
    stats = replay_stats(hub, run_name)
    assert stats.episodes == 20 and stats.inserted_episodes == 20
    arr = decode_batch(sample(hub, run_name, 4096))
    old = arr["next_observation"][:, 3] == 0.0
    args = (arr["next_observation"][:, :3], arr["next_achieved_goal"], arr["goal"], True)
    want = np.where(old, independent_reward("r3", *args), independent_reward("sparse", *args))
    np.testing.assert_allclose(arr["reward"], want, rtol=1e-5, atol=1e-5)
    assert second.terminate() == 0


@pytest.mark.slow
def test_real_actor_episodes_rewarded_and_paused(
    service: Callable[..., ServiceProcess], connect_args: list[str], hub: zenoh.Session, run_name: str
) -> None:
    """Episodes of real MuJoCo FetchReach envs from the actor service: accepted, rewarded by the
    table (no object: d1 = 0), and the actor stops while the replay says pause."""
    replay = start_replay(
        service, connect_args, run_name, "--updates-per-episode", "4", "--min-size-to-sample", "100",
        "--max-batch-size", "256",
    )  # fmt: skip
    replay.wait_for_log("replay ready")
    wait_for_queryable(hub, Keys(run_name).replay_stats)  # "ready" is logged before the hub can route to it
    service("d2sr.actor.main", "--run", run_name, *connect_args, "--n", "1", "--env", "FetchReach-v4")
    stats = wait_until(lambda: (s := replay_stats(hub, run_name)).inserts_paused and s, 60, "the pause")
    assert stats.env_id == "FetchReach-v4" and sum(stats.rejected.values()) == 0
    time.sleep(1.5)  # the episode in flight when the pause flipped arrives
    held = replay_stats(hub, run_name).inserted_episodes
    time.sleep(1.5)
    assert replay_stats(hub, run_name).inserted_episodes == held  # paused actors insert nothing
    for _ in range(10):  # 10 updates: room for two more episodes of 4 beyond the ones in flight
        arr = decode_batch(sample(hub, run_name, 256))
        want = independent_reward("r3", arr["next_observation"][:, :3], arr["next_achieved_goal"], arr["goal"], False)
        np.testing.assert_allclose(arr["reward"], want, rtol=1e-5, atol=1e-5)
        assert np.allclose(arr["next_observation"][:, :3], arr["next_achieved_goal"])  # FetchReach: ag = grip
    wait_until(lambda: replay_stats(hub, run_name).inserted_episodes > held, 30, "the actor to resume")
    # Per-actor counts: every episode the worker sent arrived, in order (episode_index from 0).
    stats = replay_stats(hub, run_name)
    assert len(stats.actors) == 1, stats.actors
    (counts,) = stats.actors.values()
    assert counts.episodes == stats.inserted_episodes and counts.next_index == counts.episodes
    assert (counts.gaps, counts.out_of_order, counts.sequence_restarts, counts.restarts) == (0, 0, 0, 0)


FAILING_PLUGIN = """
import numpy as np

def fragile(*, observation, achieved_goal, desired_goal):
    if len(observation) > 100:  # the probe and small batches pass; a large one finds the bug
        raise ZeroDivisionError("a bug in the user's reward")
    return -np.linalg.norm(achieved_goal - desired_goal, axis=-1)
"""


def test_a_dense_reward_plugin_that_raises_stops_the_replay_with_status_2_and_serves_no_batch(
    service: Callable[..., ServiceProcess],
    connect_args: list[str],
    hub: zenoh.Session,
    endpoint: str,
    run_name: str,
    tmp_path: Path,
) -> None:
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "fragile_rewards.py").write_text(FAILING_PLUGIN)
    replay = service(
        "d2sr.replay.main", "--run", run_name, *connect_args, "--dense-reward", "fragile_rewards:fragile",
        "--env", "FetchPush-v4", "--no-rate-limit", "--min-size-to-sample", "0", "--record", str(tmp_path / "ep.mcap"),
        env={"PYTHONPATH": str(plugins)},
    )  # fmt: skip
    replay.wait_for_log("replay ready")
    rng = np.random.default_rng(5)
    items = [
        (Keys(run_name).episodes("p"), make_episode(random_arrays(rng), actor_id="p", index=i).SerializeToString())
        for i in range(3)
    ]
    publish_from_process(tmp_path, endpoint, items)
    wait_inserted(hub, run_name, 3)
    assert len(sample(hub, run_name, 64).reward.data) > 0  # its rewards serve while they work
    with pytest.raises(TransportError):
        sample(hub, run_name, 256, timeout_s=5.0)  # no batch without the rewards it failed to compute
    assert replay.wait_or_kill(30.0) == 2
    log = replay.log()
    assert "dense reward 'fragile_rewards:fragile' raised: ZeroDivisionError: a bug in the user's reward" in log
    assert "stopping: the run resumes from its checkpoint once the plug-in is fixed" in log
    assert read_metadata(tmp_path / "ep.mcap")[PLUGINS_METADATA] == {
        "dense_reward": "fragile_rewards:fragile",
        "dense_reward.plugin": "fragile_rewards:fragile",
        "dense_reward.package": "",  # a module on the path, not an installed package
        "dense_reward.version": "",
    }
    assert len(list(read_episodes(tmp_path / "ep.mcap"))) == 3  # what it stored is kept


def test_a_dense_reward_plugin_that_fails_its_probe_is_refused_before_the_replay_starts(
    service: Callable[..., ServiceProcess], connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "flat_rewards.py").write_text(
        "def columns(*, observation, achieved_goal, desired_goal):\n    return observation[:, :2]\n"
    )
    replay = service(
        "d2sr.replay.main", "--run", run_name, *connect_args, "--dense-reward", "flat_rewards:columns",
        "--env", "FetchReach-v4", env={"PYTHONPATH": str(plugins)},
    )  # fmt: skip
    assert replay.wait_or_kill(60.0) == 2
    assert "refusing to start: dense reward 'flat_rewards:columns' returned shape (16, 2) for 16 rows" in replay.log()
    assert "replay ready" not in replay.log()
