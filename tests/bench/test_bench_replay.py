"""Replay benchmark (make bench): sample latency from a full 1e6-transition FetchPush buffer,
in-process and over Zenoh, each as a ratio to one TD3 update of the same batch measured in the
same test (`time_update`, one torch thread as the learner runs on this 2-core machine; goal
<= 5 %), ingest throughput from two publisher processes, bytes per stored transition. Prints
figures; asserts only correctness (no loss), never timings."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch
import zenoh
from support.bus import replay_stats
from support.processes import REPO, ServiceProcess, wait_until
from timing import assert_measured, time_update

from d2sr.core.config import ReplayConfig
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.transport import query_one
from d2sr.replay.sampler import HerSampler
from d2sr.replay.state_machine import ReplayStateMachine
from d2sr.replay.storage import EpisodeStorage
from d2sr.v1.replay_pb2 import SampleRequest

pytestmark = pytest.mark.bench

CAPACITY = 1_000_000
BATCHES = (256, 2048)

PUBLISHER = r"""
import sys, time
import numpy as np
from d2sr.core.codec import encode
from d2sr.core.config import ServiceConfig
from d2sr.core.keys import Keys
from d2sr.core.transport import open_session, reliable_publisher
from d2sr.v1.episode_pb2 import Episode

endpoint, run, actor, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
rng = np.random.default_rng(abs(hash(actor)) % 2**32)
templates = []
for _ in range(64):  # distinct content without paying for n random episodes
    ep = Episode(env_id="FetchPush-v4", actor_id=actor, phase=1)
    encode(rng.normal(1, 0.1, (51, 25)).astype(np.float32), ep.observation)
    encode(rng.normal(1, 0.1, (51, 3)).astype(np.float32), ep.achieved_goal)
    encode(rng.normal(1, 0.1, (50, 3)).astype(np.float32), ep.desired_goal)
    encode(rng.uniform(-1, 1, (50, 4)).astype(np.float32), ep.action)
    encode(np.zeros(50, np.float32), ep.is_success)
    templates.append(ep)
payloads = []
for i in range(n):
    ep = templates[i % 64]
    ep.episode_index = i
    payloads.append(ep.SerializeToString())
session = open_session(ServiceConfig(connect=(endpoint,), multicast=False))
pub = reliable_publisher(session, Keys(run).episodes(actor))
while not pub.matching_status.matching:
    time.sleep(0.05)
print("ready", flush=True)
sys.stdin.readline()
for payload in payloads:
    pub.put(payload)
time.sleep(1.0)
pub.undeclare()
session.close()
"""


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    ms = np.asarray(samples_s) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def update_ms(batch: int) -> float:
    """One TD3 update of `batch` FetchPush transitions (3 x 256), in ms, with one torch thread
    as the learner uses on a 2-core machine (its default is cpu_count // 4, at least 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // 4))
    try:
        return time_update(batch, env_id="FetchPush-v4") * 1e3
    finally:
        torch.set_num_threads(threads)


def _fill(storage: EpisodeStorage, rng: np.random.Generator) -> None:
    spec = storage.shapes
    for _ in range(storage.slots):
        storage.add(
            rng.normal(1, 0.1, (spec.steps + 1, spec.obs_dim)),
            rng.normal(1, 0.1, (spec.steps + 1, spec.goal_dim)),
            rng.normal(1, 0.1, (spec.steps, spec.goal_dim)),
            rng.uniform(-1, 1, (spec.steps, spec.act_dim)),
            np.zeros(spec.steps),
            1,
        )


def test_bench_sample_latency_in_process() -> None:
    core = ReplayStateMachine(
        ReplayConfig(env="FetchPush-v4", rate_limit=False, min_size_to_sample=0, capacity=CAPACITY)
    )
    assert core.storage is not None
    _fill(core.storage, np.random.default_rng(0))
    assert core.stored_transitions == CAPACITY
    print(f"\nreplay bench: {core.storage.bytes_per_transition:.2f} bytes per stored FetchPush transition (raw 140)")
    sampler = HerSampler("r3", 4, 0.0, 0)
    for batch in BATCHES:
        update = update_ms(batch)
        draw, full = [], []
        for _ in range(200):
            t0 = time.perf_counter()
            sampler.sample(core.storage, batch)
            t1 = time.perf_counter()
            core.sample(batch).SerializeToString()  # sample + reward + protobuf, as served
            t2 = time.perf_counter()
            draw.append(t1 - t0)
            full.append(t2 - t1)
        p50, p99 = _percentiles(draw)
        q50, q99 = _percentiles(full)
        assert_measured(update_ms=update, sample_p50_ms=p50, sample_p99_ms=p99, encoded_p50_ms=q50, encoded_p99_ms=q99)
        print(
            f"replay bench: in-process B={batch}: sample+HER+reward p50 {p50:.3f} ms p99 {p99:.3f} ms; "
            f"with SampleBatch encoding p50 {q50:.3f} ms ({q50 / update:.1%} of an update) p99 {q99:.3f} ms "
            f"({q99 / update:.1%}); one TD3 update {update:.2f} ms (goal <= 5 %)"
        )


def test_bench_ingest_and_sample_over_zenoh(
    service: Callable[..., ServiceProcess], connect_args: list[str], hub: zenoh.Session, endpoint: str, run_name: str
) -> None:
    spec = env_spec("FetchPush-v4")
    per_publisher = CAPACITY // spec.episode_steps // 2
    replay = service(
        "d2sr.replay.main",
        "--run", run_name, *connect_args, "--env", "FetchPush-v4", "--no-rate-limit", "--capacity", str(CAPACITY),
        "--min-size-to-sample", "0",
    )  # fmt: skip
    replay.wait_for_log("replay ready")
    publishers = [
        subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, endpoint, run_name, f"bench-{i}", str(per_publisher)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    try:
        for p in publishers:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        keys = Keys(run_name)
        t0 = time.perf_counter()
        for p in publishers:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()

        final = wait_until(
            lambda: (s := replay_stats(hub, run_name)).inserted_episodes >= 2 * per_publisher and s,
            300,
            "all episodes",
            interval_s=0.02,
        )
        elapsed = time.perf_counter() - t0
        for p in publishers:
            p.wait(30)
    finally:
        for p in publishers:
            if p.poll() is None:
                p.kill()
    sent = 2 * per_publisher * spec.episode_steps
    assert final.inserted_transitions == sent and sum(final.rejected.values()) == 0  # zero loss
    assert_measured(elapsed_s=elapsed, bytes_per_transition=final.bytes_per_transition)
    print(
        f"\nreplay bench: ingest {sent / elapsed:,.0f} transitions/s ({2 * per_publisher / elapsed:,.0f} episodes/s) "
        f"from 2 publisher processes, {final.inserted_episodes} of {2 * per_publisher} episodes received; "
        f"{final.bytes_per_transition:.2f} bytes per stored transition"
    )
    assert final.transitions == CAPACITY
    for batch in BATCHES:
        update = update_ms(batch)
        payload = SampleRequest(batch_size=batch).SerializeToString()
        times = []
        for i in range(120):
            t1 = time.perf_counter()
            reply = query_one(hub, keys.replay_sample, payload, timeout_s=10)
            if i >= 20:  # warm-up excluded
                times.append(time.perf_counter() - t1)
        assert len(reply) > batch * 4 * 25
        p50, p99 = _percentiles(times)
        assert_measured(update_ms=update, round_trip_p50_ms=p50, round_trip_p99_ms=p99)
        print(
            f"replay bench: over Zenoh B={batch} (query round trip to the reply payload): p50 {p50:.3f} ms "
            f"= {p50 / update:.1%} of one TD3 update ({update:.2f} ms), p99 {p99:.3f} ms = {p99 / update:.1%} "
            "(goal <= 5 %)"
        )
