"""The benchmarks' yardstick itself (timing.py), checked as an ordinary test: it times one
update and gives a finite, positive figure."""

from __future__ import annotations

import math

from timing import time_update


def test_time_update_measures_one_update() -> None:  # the benchmarks' yardstick
    seconds = time_update(64, env_id="FetchReach-v4", hidden_sizes=(32, 32), repeats=3, warmup=1)
    assert math.isfinite(seconds) and seconds > 0.0
