"""Benchmark: learner updates/s fed by a remote replay process (the learner's own Feeder with
prefetch, over Zenoh on loopback) as a ratio to a bare in-process TD3 loop on one fixed batch,
same batch size, same process, same torch threads; plus the share of wall time the update
waited for a batch. Goal: ratio >= 0.95. Prints figures, asserts nothing about speed (only that
they were measured).

Also prints `time_update(B)` (tests/bench/timing.py), the cost of one update the replay benchmark
divides its sample latency by.

Weights broadcast latency (second test): the test publishes PolicyWeights the way the learner
does (`published_unix_s` stamped first, then the actor and normalisers serialised, then
`LatestValue.put`) at random moments, to a real `d2sr-actor --n 1` collecting into a real
replay. Two clocks on the same machine: "delivered" = a separate subscriber process that
parses and validates each payload as a worker does (`Policy.offer`), stamping the time after;
"applied" = the first ActorStatus reply of the worker showing that version (polled every 2 ms),
which by design waits for the episode in hand to end (one episode, one version)."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch
import zenoh
from support.data import random_batch, random_episode
from support.processes import REPO, ServiceProcess, wait_until
from timing import assert_measured, time_update

from d2sr.core import codec
from d2sr.core.config import LearnerConfig
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE
from d2sr.core.networks import Actor, actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import LatestValue, TransportError, query_one, reliable_publisher
from d2sr.learner.feeder import Feeder
from d2sr.learner.td3 import TD3, TD3Params, make_batch
from d2sr.v1.learner_pb2 import ActorStatus, PolicyWeights
from d2sr.v1.replay_pb2 import ReplayStats

ENV = "FetchReach-v4"
EPISODES = 60
UPDATES = {256: 150, 2048: 25}


DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
CLIP = TargetClip.of("reward", "r3", 0.98)
ROUNDS = 3


def new_learner() -> tuple[TD3, Normalizer, Normalizer]:
    spec = env_spec(ENV)
    torch.manual_seed(0)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256), TD3Params.of(LearnerConfig()), DEVICE)
    return td3, Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)


def sync() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def bare_loop(batch_size: int, updates: int) -> float:
    """Updates/s of TD3 on one in-memory batch (normalisation included, as in the service)."""
    spec = env_spec(ENV)
    td3, obs_norm, goal_norm = new_learner()
    raw = random_batch(batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim, np.random.default_rng(0))
    for i in range(updates + 3):
        if i == 3:
            sync()
            start = time.perf_counter()
        obs_norm.update(raw["obs"])
        goal_norm.update(raw["goal"])
        td3.update(make_batch(**raw, obs_norm=obs_norm, goal_norm=goal_norm, device=DEVICE))
    sync()
    return updates / (time.perf_counter() - start)


def fed_loop(feeder: Feeder, updates: int) -> tuple[float, float]:
    """Updates/s and wait share of the same loop fed by the remote replay through the Feeder."""
    td3, obs_norm, goal_norm = new_learner()
    done = 0
    while done < updates + 3:
        batch = feeder.get(timeout_s=30)
        assert batch is not None, f"no batch from the replay: {dict(feeder.counts)}"
        if done == 3:  # after warm-up, with the prefetch queue as the steady state has it
            sync()
            start, wait0 = time.perf_counter(), feeder.wait_s
        obs_norm.update(batch.obs)
        goal_norm.update(batch.goal)
        td3.update(
            make_batch(
                batch.obs,
                batch.goal,
                batch.action,
                batch.reward,
                batch.next_obs,
                *CLIP.bounds(batch.reward_phase),
                obs_norm,
                goal_norm,
                DEVICE,
            )  # fmt: skip
        )
        done += 1
    sync()
    elapsed = time.perf_counter() - start
    return updates / elapsed, (feeder.wait_s - wait0) / elapsed


@pytest.mark.bench
def test_bench_learner_fed_by_remote_replay_vs_bare_loop(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str
) -> None:
    torch.set_num_threads(1)  # as the learner runs on a 2-core machine beside actors and the replay
    keys = Keys(run_name)
    replay = service(
        "d2sr.replay.main",
        "--run",
        run_name,
        "--env",
        ENV,
        "--no-rate-limit",
        "--min-size-to-sample",
        "500",
        *connect_args,
    )
    replay.wait_for_log("replay ready", 60)
    publisher = reliable_publisher(hub, keys.episodes("bench-0"))
    wait_until(lambda: publisher.matching_status.matching, 20, "the replay's episode subscriber")
    rng = np.random.default_rng(1)
    for i in range(EPISODES):
        publisher.put(random_episode(rng, ENV, "bench-0", i).SerializeToString())

    def stored() -> bool:
        stats = codec.parse(ReplayStats, query_one(hub, keys.replay_stats, timeout_s=5))
        return stats.inserted_episodes >= EPISODES

    wait_until(stored, 30, "the episodes in the replay")
    gpu = "" if DEVICE == "cuda" else " (no CUDA GPU here, so no --device cuda run)"
    print(
        f"\ndevice {DEVICE}{gpu}, torch threads {torch.get_num_threads()}, {ROUNDS} interleaved rounds per batch size"
    )
    spec = env_spec(ENV)
    for batch_size, updates in UPDATES.items():
        feeder = Feeder(hub, keys.replay_sample, spec, batch_size, prefetch=4, phase=DENSE)
        feeder.start()
        try:
            # Interleaved rounds, so load from other processes on the machine hits both alike.
            rounds = []
            for _ in range(ROUNDS):
                bare = bare_loop(batch_size, updates)
                fed, wait_share = fed_loop(feeder, updates)
                rounds.append((fed / bare, fed, bare, wait_share))
        finally:
            feeder.stop()
        for _, fed, bare, wait_share in rounds:
            assert_measured(fed_updates_per_s=fed, bare_updates_per_s=bare)
            assert 0.0 <= wait_share <= 1.0, f"wait share {wait_share}"
        ratio, fed, bare, wait_share = sorted(rounds)[len(rounds) // 2]
        update_s = time_update(batch_size, env_id=ENV, device=DEVICE)
        assert_measured(time_update_s=update_s)
        print(
            f"learner batch {batch_size}: fed by remote replay {fed:.1f} updates/s, bare in-process loop {bare:.1f} "
            f"updates/s, ratio {ratio:.3f} (median of {[round(r[0], 3) for r in rounds]}; goal >= 0.95), "
            f"wait share {wait_share:.3f}, time_update {update_s * 1e3:.2f} ms"
        )
    publisher.undeclare()


WEIGHTS_PUBLISHES = 40

DELIVERY_PROBE = r"""
import sys, time
import numpy as np
from d2sr.actor.policy import Exploration, Policy, WeightsError
from d2sr.core.config import ActorConfig, ServiceConfig
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.transport import open_session, subscribe
from d2sr.v1.learner_pb2 import PolicyWeights

endpoint, run, env = sys.argv[1], sys.argv[2], sys.argv[3]
policy = Policy(env_spec(env), run, Exploration.of(ActorConfig()), np.random.default_rng(0))
latencies = []

def on_weights(sample):
    payload = sample.payload.to_bytes()
    try:
        policy.offer(payload)  # what a worker does with an arrival: parse, check, build the network
    except WeightsError:
        return
    latencies.append(time.time() - PolicyWeights.FromString(payload).published_unix_s)

session = open_session(ServiceConfig(connect=(endpoint,), multicast=False))
sub = subscribe(session, Keys(run).weights, on_weights)
print("ready", flush=True)
sys.stdin.readline()
sub.undeclare()
session.close()
print(" ".join(f"{x:.6f}" for x in latencies), flush=True)
"""


def learner_weights(run: str, version: int, actor: Actor, obs_norm: Normalizer, goal_norm: Normalizer) -> bytes:
    """PolicyWeights as `Learner.publish_weights` builds them: stamped before serialising."""
    weights = PolicyWeights(run=run, env_id=ENV, version=version, phase=DENSE, published_unix_s=time.time())
    actor_to_proto(actor, weights)
    weights.observation_normalizer.CopyFrom(obs_norm.to_proto())
    weights.goal_normalizer.CopyFrom(goal_norm.to_proto())
    return weights.SerializeToString()


@pytest.mark.bench
def test_bench_weights_broadcast_latency(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, endpoint: str
) -> None:
    keys = Keys(run_name)
    spec = env_spec(ENV)
    replay = service("d2sr.replay.main", "--run", run_name, "--env", ENV, "--no-rate-limit", *connect_args)
    replay.wait_for_log("replay ready", 60)
    probe = subprocess.Popen(
        [sys.executable, "-c", DELIVERY_PROBE, endpoint, run_name, ENV],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert probe.stdout is not None and probe.stdout.readline().strip() == "ready"
        torch.manual_seed(0)
        actor_net = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256))
        rng = np.random.default_rng(0)
        obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
        obs_norm.update(rng.normal(size=(100, spec.obs_dim)))
        goal_norm.update(rng.normal(size=(100, spec.goal_dim)))
        latest = LatestValue(hub, keys.weights)
        latest.put(learner_weights(run_name, 1, actor_net, obs_norm, goal_norm))
        worker = "wl-0"
        proc = service(
            "d2sr.actor.main", "--run", run_name, "--env", ENV, "--n", "1", "--id-prefix", "wl", *connect_args
        )
        proc.wait_for_log("actor ready", 60)

        def status() -> ActorStatus | None:
            try:
                return codec.parse(ActorStatus, query_one(hub, keys.actor_status(worker), timeout_s=5))
            except TransportError:  # not declared yet
                return None

        wait_until(lambda: (s := status()) is not None and s.episodes >= 3, 60, "the worker collecting")
        first = status()
        assert first is not None
        applied = []
        for version in range(2, WEIGHTS_PUBLISHES + 2):
            time.sleep(float(rng.uniform(0.05, 0.25)))  # land anywhere within an episode
            payload = learner_weights(run_name, version, actor_net, obs_norm, goal_norm)
            published = PolicyWeights.FromString(payload).published_unix_s
            latest.put(payload)
            while (s := status()) is None or s.weights_version < version:
                time.sleep(0.002)
            applied.append(time.time() - published)
        last = status()
        assert last is not None
        episode_ms = spec.episode_steps / max(last.steps_per_s, 1e-9) * 1e3
        latest.undeclare()
        assert proc.terminate() == 0
        assert probe.stdin is not None
        probe.stdin.write("done\n")
        probe.stdin.flush()
        delivered = [float(x) for x in probe.stdout.readline().split()]
        probe.wait(30)
    finally:
        if probe.poll() is None:
            probe.kill()
    assert len(delivered) == WEIGHTS_PUBLISHES + 1  # every version reached the probe
    d50, d99 = (float(np.percentile(np.asarray(delivered) * 1e3, q)) for q in (50, 99))
    a50, a99 = (float(np.percentile(np.asarray(applied) * 1e3, q)) for q in (50, 99))
    assert_measured(delivered_p50_ms=d50, delivered_p99_ms=d99, applied_p50_ms=a50, applied_p99_ms=a99)
    assert_measured(episode_ms=episode_ms)
    print(
        f"\nweights broadcast ({ENV} 3x256 actor, {len(payload) / 1e3:.0f} kB, {WEIGHTS_PUBLISHES} publishes): "
        f"publish -> delivered and validated in another process p50 {d50:.2f} ms p99 {d99:.2f} ms; "
        f"publish -> applied in a collecting worker p50 {a50:.1f} ms p99 {a99:.1f} ms "
        f"(one episode there takes ~{episode_ms:.0f} ms at {last.steps_per_s:.0f} steps/s; 2 ms polling)"
    )
