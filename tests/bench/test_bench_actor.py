"""Benchmark: a worker's env steps/s while publishing, as a ratio to a bare gymnasium loop with
the same policy network (same weights, same exploration) measured in the same run, and the
aggregate steps/s of `--n 1` and `--n 2`. Prints figures, asserts nothing about timings.

Episodes go to a live replay process (rate limiter off, as no learner samples here).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch
import zenoh
from support.processes import ServiceProcess, wait_until
from timing import assert_measured

from d2sr.actor.policy import Exploration, Policy
from d2sr.core import codec
from d2sr.core.config import ActorConfig
from d2sr.core.envs import env_spec, make_env
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE
from d2sr.core.networks import Actor, actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.transport import LatestValue, TransportError, query_one
from d2sr.v1.learner_pb2 import ActorStatus, PolicyWeights

ENV = "FetchPush-v4"
WINDOW_S = 12.0
WARMUP_EPISODES = 3


def paper_weights(run: str, version: int) -> PolicyWeights:
    """The paper's 3 x 256 actor (random init) with fitted normalisers, as the learner sends it."""
    spec = env_spec(ENV)
    torch.manual_seed(0)
    weights = PolicyWeights(run=run, env_id=ENV, version=version, phase=DENSE)
    actor_to_proto(Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256)), weights)
    rng = np.random.default_rng(0)
    obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
    obs_norm.update(rng.normal(0.5, 0.3, (1000, spec.obs_dim)))
    goal_norm.update(rng.normal(1.0, 0.1, (1000, spec.goal_dim)))
    weights.observation_normalizer.CopyFrom(obs_norm.to_proto())
    weights.goal_normalizer.CopyFrom(goal_norm.to_proto())
    return weights


def bare_loop_steps_per_s(
    weights: PolicyWeights, duration_s: float = WINDOW_S, started: Callable[[], None] | None = None
) -> float:
    """A plain gymnasium loop acting with the same network and exploration, one torch thread,
    for about `duration_s` after a short warm-up (whole episodes)."""
    spec = env_spec(ENV)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = Policy(spec, weights.run, Exploration.of(ActorConfig()), np.random.default_rng(0))
        policy.offer(weights.SerializeToString())
        policy.commit()
        env = make_env(ENV)
        steps, episode, start = 0, 0, 0.0
        while True:
            if episode == WARMUP_EPISODES:
                start, steps = time.perf_counter(), 0
                if started is not None:
                    started()
            elif episode > WARMUP_EPISODES and time.perf_counter() - start >= duration_s:
                break
            o, _ = env.reset(seed=episode)
            for _ in range(spec.episode_steps):
                o, *_ = env.step(policy.act(o["observation"], o["desired_goal"]))
                steps += 1
            episode += 1
        elapsed = time.perf_counter() - start
        env.close()
    finally:
        torch.set_num_threads(threads)
    return steps / elapsed


def _bare_loop_process(payload: bytes, out: mp.Queue) -> None:
    """Spawned: the bare loop beside a worker, reporting its start and its figure on `out`."""
    weights = PolicyWeights()
    weights.ParseFromString(payload)
    out.put(bare_loop_steps_per_s(weights, WINDOW_S, started=lambda: out.put("started")))


def env_steps(session: zenoh.Session, run: str, actor_ids: list[str]) -> dict[str, ActorStatus]:
    keys = Keys(run)
    return {a: codec.parse(ActorStatus, query_one(session, keys.actor_status(a))) for a in actor_ids}


def measure(
    service: Callable[..., ServiceProcess],
    hub: zenoh.Session,
    run: str,
    connect_args: list[str],
    n: int,
    beside: PolicyWeights | None = None,
) -> tuple[float, list[float], float | None]:
    """(aggregate steps/s, per-worker steps/s, bare-loop steps/s) of `d2sr-actor --n n` over
    WINDOW_S. With `beside`, a bare loop with those weights runs in its own process over the
    same window, so that outside load weighs on both alike."""
    prefix = f"b{n}"
    ids = [f"{prefix}-{i}" for i in range(n)]
    proc = service("d2sr.actor.main", "--run", run, "--env", ENV, "--n", str(n), "--id-prefix", prefix, *connect_args)
    proc.wait_for_log("actor ready", 60)

    def ready() -> bool:
        try:
            return all(s.weights_version == 1 and s.episodes >= 3 for s in env_steps(hub, run, ids).values())
        except TransportError:  # a worker's queryable is not declared yet
            return False

    # Measure once every worker acts with the weights and has published a few episodes.
    wait_until(
        ready,
        60,
        f"--n {n} workers publishing with the weights",
        interval_s=0.5,
    )
    bare_proc, out = None, None
    if beside is not None:
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        bare_proc = ctx.Process(target=_bare_loop_process, args=(beside.SerializeToString(), out))
        bare_proc.start()
        assert out.get(timeout=60) == "started"
    t0, s0 = time.monotonic(), env_steps(hub, run, ids)
    time.sleep(WINDOW_S)
    t1, s1 = time.monotonic(), env_steps(hub, run, ids)
    bare = None
    if bare_proc is not None and out is not None:
        bare = float(out.get(timeout=60))
        bare_proc.join(10)
    assert proc.terminate() == 0
    per_worker = [(s1[a].env_steps - s0[a].env_steps) / (t1 - t0) for a in ids]
    paused = [a for a in ids if s1[a].paused]
    if paused:
        print(f"  note: paused at the end of the window: {paused}")
    return sum(per_worker), per_worker, bare


@pytest.mark.bench
def test_bench_actor_steps_per_s(
    hub: zenoh.Session, run_name: str, connect_args: list[str], service: Callable[..., ServiceProcess]
) -> None:
    keys = Keys(run_name)
    weights = paper_weights(run_name, 1)
    latest = LatestValue(hub, keys.weights)
    latest.put(weights.SerializeToString())

    replay = service("d2sr.replay.main", "--run", run_name, "--env", ENV, "--no-rate-limit", *connect_args)
    replay.wait_for_log("replay ready", 60)

    # Interleaved, so that load from elsewhere on the machine biases both sides alike.
    load_before = os.getloadavg()[0]
    bare = bare_loop_steps_per_s(weights)
    one, _, _ = measure(service, hub, run_name, connect_args, 1)
    bare_after = bare_loop_steps_per_s(weights)
    two, per_two, _ = measure(service, hub, run_name, connect_args, 2)
    one_beside, _, bare_beside = measure(service, hub, run_name, connect_args, 1, beside=weights)
    assert bare_beside is not None
    assert_measured(bare=bare, bare_after=bare_after, one=one, two=two, one_beside=one_beside, bare_beside=bare_beside)
    assert_measured(**{f"worker {i} of --n 2": x for i, x in enumerate(per_two)})
    baseline = (bare + bare_after) / 2

    print(
        f"\nd2sr-actor benchmark on {ENV}, 3x256 actor with exploration, "
        "episodes published to a live d2sr-replay (rate limiter off)"
    )
    print(
        f"  load average (1 min) before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    print(f"  bare gymnasium loop, same network:  {bare:7.0f} steps/s before, {bare_after:7.0f} after the --n 1 run")
    print(
        f"  one worker (--n 1) while publishing: {one:7.0f} steps/s = {one / baseline:.3f} x the bare loop (goal >= 0.95)"
    )
    print(
        f"  same window, bare loop in its own process beside the worker: worker {one_beside:.0f}, bare"
        f" {bare_beside:.0f} steps/s = {one_beside / bare_beside:.3f} x (robust to outside load)"
    )
    print(f"  aggregate --n 1: {one:7.0f} steps/s")
    print(f"  aggregate --n 2: {two:7.0f} steps/s (workers: {', '.join(f'{x:.0f}' for x in per_two)})")
    latest.undeclare()
