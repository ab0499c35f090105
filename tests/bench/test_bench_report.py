"""Benchmark: one bootstrap of `d2sr report`'s statistics (2,000 resamples, five seeds a side,
rliable's `get_interval_estimates`), with the per-resample statistic computed in numpy
(d2sr.analysis.comparison) against rliable's own scipy-backed one, interleaved in one run. Prints
seconds a bootstrap and the ratio; asserts only that both give the same estimates.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from rliable import library as rly
from rliable import metrics
from timing import assert_measured

from d2sr.analysis.comparison import BOOTSTRAP_REPS, SEED, interquartile_mean, probability_of_improvement

pytestmark = pytest.mark.bench

ROUNDS = 3
D2SR = np.array([[0.95], [0.98], [0.99], [0.97], [0.90]])  # push-120's shape: five seeds a side
SPARSE = np.array([[0.19], [0.07], [0.37], [0.05], [0.21]])


def _bootstrap(statistic: Callable[..., float], *groups: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(point, interval, seconds) of one stratified bootstrap, seeded as the report seeds it
    (rliable draws the resamples from numpy's global generator)."""
    np.random.seed(SEED)
    start = time.perf_counter()
    point, interval = rly.get_interval_estimates({"x": groups}, statistic, reps=BOOTSTRAP_REPS)
    return float(np.asarray(point["x"]).reshape(-1)[0]), np.asarray(interval["x"], float), time.perf_counter() - start


def test_report_statistics_numpy_against_rliables_metrics() -> None:
    cases = {
        "probability of improvement": (probability_of_improvement, metrics.probability_of_improvement, (D2SR, SPARSE)),
        "IQM": (
            lambda s: np.array([interquartile_mean(s)]),
            lambda s: np.array([metrics.aggregate_iqm(s)]),
            (D2SR,),
        ),
    }
    for name, (ours, theirs, groups) in cases.items():
        times: dict[str, list[float]] = {"ours": [], "rliable": []}
        for _ in range(ROUNDS):  # interleaved: a load change on the machine hits both
            for label, statistic in (("ours", ours), ("rliable", theirs)):
                point, interval, seconds = _bootstrap(statistic, *groups)
                times[label].append(seconds)
                if label == "ours":
                    mine = (point, interval)
                else:
                    assert point == pytest.approx(mine[0]) and np.allclose(interval, mine[1]), (name, interval, mine)
        ours_s, theirs_s = (float(np.median(times[k])) for k in ("ours", "rliable"))
        assert_measured(numpy_s=ours_s, rliable_s=theirs_s)
        print(
            f"\n{name}, {BOOTSTRAP_REPS} resamples: numpy {ours_s:.2f} s, rliable's metric {theirs_s:.2f} s "
            f"(median of {ROUNDS}); {theirs_s / ours_s:.1f}x; same estimates"
        )
