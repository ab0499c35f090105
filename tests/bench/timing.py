"""The benchmarks' yardstick (the time of one TD3 update here, by which the replay benchmark
divides its sample latency and the learner benchmark prints beside its figures) and the check
every benchmark makes of what it measured before printing it."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
from support.data import random_batch

from d2sr.core.envs import env_spec

# -- the benchmarks' yardstick ------------------------------------------------------------


def time_update(
    batch_size: int,
    *,
    env_id: str = "FetchPush-v4",
    hidden_sizes: Sequence[int] = (256, 256, 256),
    device: str = "cpu",
    repeats: int = 20,
    warmup: int = 3,
) -> float:
    """Seconds one TD3 update of `batch_size` takes here (normalisation included), median of
    `repeats`. The replay benchmark divides its sample latency by it."""
    import torch

    from d2sr.core.config import LearnerConfig
    from d2sr.core.normalizer import Normalizer
    from d2sr.learner.td3 import TD3, TD3Params, make_batch

    spec = env_spec(env_id)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, hidden_sizes, TD3Params.of(LearnerConfig()), device)
    obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
    raw = random_batch(batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim, np.random.default_rng(0))
    times = []
    for i in range(warmup + repeats):
        start = time.perf_counter()
        obs_norm.update(raw["obs"])
        goal_norm.update(raw["goal"])
        td3.update(make_batch(**raw, obs_norm=obs_norm, goal_norm=goal_norm, device=device))
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return float(np.median(times))


def assert_measured(**figures: float) -> None:
    """Every figure a benchmark measured is a finite number above zero: a time that is 0, NaN or
    infinite, or a rate of nothing, means the measurement did not happen, whatever it prints."""
    bad = {name: value for name, value in figures.items() if not (math.isfinite(value) and value > 0)}
    assert not bad, f"not measured (not finite and > 0): {bad}"
