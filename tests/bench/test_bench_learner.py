"""Benchmark: learner updates/s fed by a remote replay process (the learner's own Feeder with
prefetch, over Zenoh on loopback) as a ratio to a bare in-process TD3 loop on one fixed batch,
same batch size, same process, same torch threads; plus the share of wall time the update
waited for a batch. Goal: ratio >= 0.95. Prints figures, asserts nothing about speed.

Also prints `time_update(B)` (d2sr.learner.td3), the cost of one update the replay benchmark
divides its sample latency by."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
import torch
import zenoh
from support import ServiceProcess, wait_until

from d2sr.core import codec
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE
from d2sr.core.normalizer import Normalizer
from d2sr.core.rewards import reward
from d2sr.core.transport import query_one, reliable_publisher
from d2sr.learner.feeder import Feeder
from d2sr.learner.td3 import TD3, TD3Params, make_batch, random_batch, time_update
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.replay_pb2 import ReplayStats

ENV = "FetchReach-v4"
EPISODES = 60
UPDATES = {256: 150, 2048: 25}


def episode(rng: np.random.Generator, index: int) -> Episode:
    spec = env_spec(ENV)
    t = spec.episode_steps
    ep = Episode(env_id=ENV, actor_id="bench-0", episode_index=index, phase=DENSE)  # type: ignore[arg-type]
    codec.encode(rng.normal(size=(t + 1, spec.obs_dim)).astype(np.float32), ep.observation)
    codec.encode(rng.normal(size=(t + 1, spec.goal_dim)).astype(np.float32), ep.achieved_goal)
    codec.encode(rng.normal(size=(t, spec.goal_dim)).astype(np.float32), ep.desired_goal)
    codec.encode(rng.uniform(-1, 1, size=(t, spec.act_dim)).astype(np.float32), ep.action)
    codec.encode(np.zeros(t, np.float32), ep.is_success)
    return ep


DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
ROUNDS = 3


def new_learner() -> tuple[TD3, Normalizer, Normalizer]:
    spec = env_spec(ENV)
    torch.manual_seed(0)
    td3 = TD3(
        spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256), TD3Params(), reward("r3").return_range(0.98), DEVICE
    )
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
            make_batch(batch.obs, batch.goal, batch.action, batch.reward, batch.next_obs, obs_norm, goal_norm, DEVICE)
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
        publisher.put(episode(rng, i).SerializeToString())

    def stored() -> bool:
        stats = codec.parse(ReplayStats, query_one(hub, keys.replay_stats, timeout_s=5))
        return stats.inserted_episodes >= EPISODES

    wait_until(stored, 30, "the episodes in the replay")
    print(f"\ndevice {DEVICE}, torch threads {torch.get_num_threads()}, {ROUNDS} interleaved rounds per batch size")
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
        ratio, fed, bare, wait_share = sorted(rounds)[len(rounds) // 2]
        print(
            f"learner batch {batch_size}: fed by remote replay {fed:.1f} updates/s, bare in-process loop {bare:.1f} "
            f"updates/s, ratio {ratio:.3f} (median of {[round(r[0], 3) for r in rounds]}; goal >= 0.95), "
            f"wait share {wait_share:.3f}, time_update {time_update(batch_size, env_id=ENV, device=DEVICE) * 1e3:.2f} ms"
        )
    publisher.undeclare()
