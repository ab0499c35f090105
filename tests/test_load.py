"""Load: 8 publisher processes put valid episodes at full rate (reliable, BLOCK congestion
control) into one replay for a bounded time while the test samples from it.

Shows: zero episodes lost (sent = stored + evicted = inserted), memory bounded by the capacity
(the replay's RSS from /proc stays below a bound derived from its storage and its queue, and
does not grow once the buffer is full), and the sample latency under that load (printed).

CI runs 30 s; `D2SR_LOAD_SECONDS=300 pytest tests/test_load.py -s` runs it for several minutes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.bus import replay_stats, wait_for_queryable
from support.processes import REPO, ServiceProcess, free_port, wait_until

from d2sr.core.keys import Keys
from d2sr.core.transport import query_one
from d2sr.v1.replay_pb2 import SampleBatch, SampleRequest

ENV = "FetchReach-v4"
PUBLISHERS = 8
SECONDS = float(os.environ.get("D2SR_LOAD_SECONDS", "30"))
CAPACITY = 200_000  # transitions: 4000 FetchReach episodes, filled in seconds, then evicting
QUEUE_SIZE = 4096  # the replay server's event queue (services/replay/server.py)
# Every session here, publishers and replay, runs with d2sr's lossless Zenoh settings
# (core/transport.LOSSLESS): with Zenoh's defaults this load lost episodes (docs/reliability.md).

# One publisher: valid episodes as fast as the replay takes them, for `seconds`; prints how many
# it sent, then keeps its session open until the test says the replay has them all (closing a
# session can drop what is still in its transmit queue, which would not be the replay's loss).
PUBLISHER = r"""
import json, sys, time
import numpy as np
from d2sr.core import codec
from d2sr.core.config import ServiceConfig
from d2sr.core.envs import env_spec
from d2sr.core.transport import reliable_publisher, zenoh_config
from d2sr.v1.episode_pb2 import Episode
import zenoh

endpoint, run, actor, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
spec = env_spec("FetchReach-v4")
t = spec.episode_steps
rng = np.random.default_rng(abs(hash(actor)) % 2**32)
templates = []
for _ in range(8):
    ep = Episode(env_id=spec.env_id, actor_id=actor, phase=1)
    codec.encode(rng.normal(size=(t + 1, spec.obs_dim)).astype(np.float32), ep.observation)
    codec.encode(rng.normal(size=(t + 1, spec.goal_dim)).astype(np.float32), ep.achieved_goal)
    codec.encode(rng.normal(size=(t, spec.goal_dim)).astype(np.float32), ep.desired_goal)
    codec.encode(rng.uniform(-1, 1, size=(t, spec.act_dim)).astype(np.float32), ep.action)
    codec.encode(rng.integers(0, 2, t).astype(np.float32), ep.is_success)
    templates.append(ep)
session = zenoh.open(zenoh_config(ServiceConfig(connect=(endpoint,), multicast=False)))
pub = reliable_publisher(session, f"d2sr/{run}/episodes/{actor}")
while not pub.matching_status.matching:
    time.sleep(0.05)
print("publishing", flush=True)
sent, start = 0, time.monotonic()
while time.monotonic() - start < seconds:
    ep = templates[sent % len(templates)]
    ep.episode_index = sent
    pub.put(ep.SerializeToString())
    sent += 1
print(json.dumps({"actor": actor, "sent": sent, "bytes": len(ep.SerializeToString())}), flush=True)
sys.stdin.readline()
pub.undeclare()
session.close()
"""


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


@pytest.mark.slow
def test_eight_publishers_at_full_rate_lose_nothing_in_bounded_memory(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    direct = f"tcp/127.0.0.1:{free_port()}"  # publishers connect to the replay itself: its ingest is measured
    replay = service(
        "d2sr.replay.main",
        *("--run", run_name, "--env", ENV, "--capacity", str(CAPACITY), "--no-rate-limit", "--listen", direct),
        *("--min-size-to-sample", "0", "--max-batch-size", "4096"),
        *connect_args,
    )
    replay.wait_for_log("replay ready", 60)
    rss_ready = rss_bytes(replay.pid)
    wait_for_queryable(hub, Keys(run_name).replay_stats)  # "ready" is logged before the hub can route to it
    empty = replay_stats(hub, run_name, timeout_s=30)
    storage_bytes = int(empty.capacity_transitions * empty.bytes_per_transition)

    publishers = [
        subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, direct, run_name, f"l-{i}", str(SECONDS)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for i in range(PUBLISHERS)
    ]
    try:
        for proc in publishers:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "publishing"
        started = time.monotonic()
        latencies: list[float] = []
        rss: list[tuple[float, int]] = []
        full_at: list[float] = []
        done = threading.Event()

        def watch_memory() -> None:
            while not done.wait(0.25) and replay.alive():
                rss.append((time.monotonic() - started, rss_bytes(replay.pid)))

        watcher = threading.Thread(target=watch_memory, daemon=True)
        watcher.start()
        request = SampleRequest(batch_size=256).SerializeToString()
        while time.monotonic() - started < SECONDS:
            t0 = time.perf_counter()
            batch = SampleBatch.FromString(query_one(hub, Keys(run_name).replay_sample, request, timeout_s=30))
            latencies.append(time.perf_counter() - t0)
            if not full_at and batch.inserted_transitions >= CAPACITY:
                full_at.append(time.monotonic() - started)
            time.sleep(0.01)  # a learner's pace, not a second flood
        results = [json.loads(proc.stdout.readline()) for proc in publishers]  # type: ignore[union-attr]
        sent = sum(r["sent"] for r in results)
        final = wait_until(
            lambda: (s := replay_stats(hub, run_name, timeout_s=30)).inserted_episodes >= sent and s,
            120,
            f"all {sent} sent episodes inserted",
            interval_s=0.5,
        )
        elapsed = time.monotonic() - started
        done.set()
        watcher.join()
    finally:
        for proc in publishers:
            if proc.poll() is None:
                proc.stdin.write("close\n")  # type: ignore[union-attr]
                proc.stdin.flush()  # type: ignore[union-attr]
        for proc in publishers:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()

    # Zero lost: every sent episode inserted once, each either stored or evicted (FIFO).
    assert final.inserted_episodes == sent and dict(final.rejected) == {}
    assert final.episodes + final.evicted_episodes == final.inserted_episodes
    assert final.transitions == final.capacity_transitions and final.evicted_episodes > 0

    payload = max(r["bytes"] for r in results)
    lat = np.array(latencies) * 1e3
    print(
        f"\nload: {PUBLISHERS} publishers x {SECONDS:.0f} s: {sent} episodes sent = {final.inserted_episodes} inserted "
        f"= {final.episodes} stored + {final.evicted_episodes} evicted; {sent / elapsed:.0f} episodes/s "
        f"({sent * payload / elapsed / 1e6:.1f} MB/s); buffer full after {full_at[0]:.1f} s\n"
        f"replay RSS: ready {rss_ready / 2**20:.0f} MiB, peak {max(b for _, b in rss) / 2**20:.0f} MiB "
        f"(storage {storage_bytes / 2**20:.1f} MiB; {sent * payload / 2**20:.0f} MiB passed through)\n"
        f"sample latency (batch 256, {len(lat)} requests under load): p50 {np.percentile(lat, 50):.1f} ms, "
        f"p95 {np.percentile(lat, 95):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms"
    )
    print("replay RSS every 2 s (MiB):", [round(b / 2**20) for _, b in rss[::8]])
    # Memory: bounded by what the capacity and the event queue can hold, and flat once full.
    # Zenoh keeps rx/tx batches per link (about 20 MiB per full-rate publisher measured here).
    bound = rss_ready + storage_bytes + QUEUE_SIZE * payload + PUBLISHERS * 24 * 2**20 + 32 * 2**20
    peak = max(b for _, b in rss)
    assert full_at, "the buffer never filled: the load was too light to show eviction"
    steady = [b for t, b in rss if t >= max(full_at[0] + 2.0, SECONDS / 3)]  # after Zenoh's buffers grew
    assert peak < bound, f"RSS {peak / 2**20:.0f} MiB above the bound {bound / 2**20:.0f} MiB"
    if len(steady) >= 8:
        first, last = np.median(steady[: len(steady) // 4]), np.median(steady[-len(steady) // 4 :])
        assert last - first < 32 * 2**20, f"RSS grew {(last - first) / 2**20:.0f} MiB while full: a leak"

    assert replay.terminate() == 0
