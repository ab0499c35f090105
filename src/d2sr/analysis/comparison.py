"""The statistics of a comparison over seeds, for `d2sr report` (docs/results.md, push-120).

One score per run (its `d2sr evaluate` success rate); seeds are the samples, so the intervals
here cover the seed-to-seed variance, which the per-run Wilson intervals (episodes) do not.

- per method: mean, interquartile mean (IQM) and their 95 % stratified bootstrap intervals,
  and the probability that D2SR improves on each other method (rliable, Agarwal et al. 2021);
- D2SR against each other method: a one-sided Welch t-test, an exact permutation test of the
  difference in means, and that difference with its 95 % Welch interval (scipy.stats);
- per seed: the env steps at which the 5-epoch moving mean of test success first reaches a
  threshold, and how long after the switch it first reached one;
- a variant beyond the paper against D2SR, seed by seed: the difference in env steps and updates
  until that recovery, with an exact one-sided sign-flip test of the pairs;
- per method: the mean width of its band over seeds after the switch (the paper's "shadow").
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import reduce

import numpy as np

BOOTSTRAP_REPS = 2_000
"""Bootstrap resamples (rliable's default for the probability of improvement): with 3 to 5 seeds
a method has at most 126 distinct resamples."""
CONFIDENCE = 0.95
MOVING_MEAN_EPOCHS = 5
REACH_TOLERANCE = 1e-9
"""A moving mean this close below a threshold reaches it: float sums of tied tests round either way."""
SEED = 0
"""The bootstrap's seed: a report regenerated from the same files prints the same intervals."""


@dataclass(frozen=True)
class MethodScores:
    """One method's scores over seeds and their aggregates."""

    name: str
    scores: tuple[float, ...]
    mean: float
    mean_ci: tuple[float, float]
    iqm: float
    iqm_ci: tuple[float, float]


@dataclass(frozen=True)
class Versus:
    """D2SR (x) against another method (y) over seeds."""

    x: str
    y: str
    probability_of_improvement: float
    """P(a random seed of x scores above a random seed of y), ties counting half."""
    poi_ci: tuple[float, float]
    mean_difference: float
    difference_ci: tuple[float, float]
    """95 % Welch interval of mean(x) - mean(y)."""
    welch_p: float
    """One-sided: H1 mean(x) > mean(y)."""
    permutation_p: float
    """Exact, one-sided, over every split of the pooled seeds into the two groups."""


@contextlib.contextmanager
def _seeded_bootstrap() -> Iterator[None]:
    """numpy's global generator seeded with SEED for the bootstrap, the caller's state restored
    after: rliable's StratifiedBootstrap draws its resamples with `np.random.choice`, not from the
    `random_state` it takes (rliable 1.2), so only this makes the intervals reproducible."""
    saved = np.random.get_state()
    np.random.seed(SEED)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _scores(values: Sequence[float]) -> np.ndarray:
    """rliable's layout: runs x tasks (one task here)."""
    return np.asarray(values, dtype=float).reshape(-1, 1)


# rliable's own metrics, in numpy: theirs go through scipy (trim_mean, mannwhitneyu), whose
# per-call argument checks cost about 3 ms, 2,000 times a bootstrap and several bootstraps a
# report (30 s). rliable's bootstrap draws the resamples either way; the test holds the two equal.


def interquartile_mean(scores: np.ndarray) -> float:
    """rliable's `aggregate_iqm`: the 25 % trimmed mean over all runs and tasks."""
    flat = np.sort(scores, axis=None)
    cut = int(0.25 * flat.size)
    return float(flat[cut : flat.size - cut].mean())


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """rliable's `probability_of_improvement`: P(X > Y) + P(X = Y) / 2 over every pair of runs
    (Mann-Whitney's U over n_x * n_y), averaged over tasks."""
    x, y = scores_x[:, None, :], scores_y[None, :, :]
    per_task = np.mean((x > y) + 0.5 * (x == y), axis=(0, 1))
    return float(per_task.mean())


def _interval(array: np.ndarray) -> tuple[float, float]:
    low, high = np.asarray(array, dtype=float).reshape(2, -1)[:, 0]
    return float(low), float(high)


def method_scores(groups: dict[str, Sequence[float]]) -> list[MethodScores]:
    """Mean and IQM with stratified bootstrap intervals for each method with one seed or more
    (NaN intervals with one seed: there is no spread to resample)."""
    from rliable import library as rly
    from rliable import metrics

    def aggregates(scores: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(scores), interquartile_mean(scores)])

    data = {name: _scores(values) for name, values in groups.items() if len(values) > 0}
    with _seeded_bootstrap():
        points, intervals = rly.get_interval_estimates(
            data,
            aggregates,
            reps=BOOTSTRAP_REPS,
            confidence_interval_size=CONFIDENCE,
        )
    out = []
    for name in data:
        lows, highs = np.asarray(intervals[name], dtype=float)
        if len(data[name]) < 2:  # a bootstrap of one seed is that seed: no interval
            lows, highs = np.full(2, math.nan), np.full(2, math.nan)
        out.append(
            MethodScores(
                name=name,
                scores=tuple(float(v) for v in data[name][:, 0]),
                mean=float(points[name][0]),
                mean_ci=(float(lows[0]), float(highs[0])),
                iqm=float(points[name][1]),
                iqm_ci=(float(lows[1]), float(highs[1])),
            )
        )
    return out


def permutation_p(x: Sequence[float], y: Sequence[float]) -> float:
    """Exact one-sided p of mean(x) - mean(y) over all relabellings of the pooled scores."""
    from scipy import stats

    result = stats.permutation_test(
        (np.asarray(x, float), np.asarray(y, float)),
        lambda a, b, axis: np.mean(a, axis=axis) - np.mean(b, axis=axis),
        permutation_type="independent",
        alternative="greater",
        n_resamples=np.inf,  # every split: exact
        vectorized=True,
    )
    return float(result.pvalue)


def paired_permutation_p(x: Sequence[float], y: Sequence[float]) -> float:
    """Exact one-sided p that x is below y pair by pair (H1: the mean of x - y is below 0), over
    every sign flip of the pairs' differences (2^n of them); NaN with fewer than two pairs. With
    three pairs the smallest possible p is 1/8."""
    from scipy import stats

    if len(x) != len(y):
        raise ValueError(f"paired samples differ in length: {len(x)} and {len(y)}")
    if len(x) < 2:
        return math.nan
    result = stats.permutation_test(
        (np.asarray(x, float), np.asarray(y, float)),
        lambda a, b, axis: np.mean(a - b, axis=axis),
        permutation_type="samples",  # swap within a pair: a seed's two runs stay a pair
        alternative="less",
        n_resamples=np.inf,  # every flip: exact
        vectorized=True,
    )
    return float(result.pvalue)


def versus(x_name: str, x: Sequence[float], y_name: str, y: Sequence[float]) -> Versus:
    """x against y; NaN where a statistic is undefined (fewer than two seeds, or no spread)."""
    from rliable import library as rly
    from scipy import stats

    xs, ys = np.asarray(x, float), np.asarray(y, float)
    with _seeded_bootstrap():
        point, interval = rly.get_interval_estimates(
            {"poi": (_scores(xs), _scores(ys))},
            probability_of_improvement,
            reps=BOOTSTRAP_REPS,
            confidence_interval_size=CONFIDENCE,
        )
    nan2 = (math.nan, math.nan)
    welch_p, difference_ci = math.nan, nan2
    if len(xs) >= 2 and len(ys) >= 2 and (np.ptp(xs) > 0 or np.ptp(ys) > 0):
        with warnings.catch_warnings():
            # One method's seeds may score alike (D2S at the floor: 0.05, 0.05); its variance is
            # then 0 up to rounding, which scipy warns of, and Welch's test takes as it is.
            warnings.filterwarnings("ignore", message="Precision loss occurred", category=RuntimeWarning)
            test = stats.ttest_ind(xs, ys, equal_var=False, alternative="greater")
            two_sided = stats.ttest_ind(xs, ys, equal_var=False)
        welch_p = float(test.pvalue)
        ci = two_sided.confidence_interval(CONFIDENCE)
        difference_ci = (float(ci.low), float(ci.high))
    return Versus(
        x=x_name,
        y=y_name,
        probability_of_improvement=float(np.asarray(point["poi"]).reshape(-1)[0]),
        poi_ci=_interval(interval["poi"]) if len(xs) >= 2 and len(ys) >= 2 else nan2,
        mean_difference=float(xs.mean() - ys.mean()),
        difference_ci=difference_ci,
        welch_p=welch_p,
        permutation_p=permutation_p(xs, ys) if len(xs) >= 2 and len(ys) >= 2 else math.nan,  # scipy's minimum
    )


def moving_mean(values: np.ndarray, window: int = MOVING_MEAN_EPOCHS) -> np.ndarray:
    """Trailing mean over the last `window` epochs (fewer at the start); NaN epochs skipped."""
    values = np.asarray(values, dtype=float)
    out = np.full(len(values), np.nan)
    for i in range(len(values)):
        seen = values[max(0, i - window + 1) : i + 1]
        seen = seen[~np.isnan(seen)]
        if len(seen):
            out[i] = seen.mean()
    return out


def first_reaching_row(success: np.ndarray, threshold: float) -> int | None:
    """Index of the first row whose 5-epoch moving mean of test success is >= threshold (None
    if none), counting only full windows so one lucky first epoch does not count."""
    smoothed = moving_mean(success)
    for i in range(MOVING_MEAN_EPOCHS - 1, len(smoothed)):
        # A mean of exactly the threshold (15 of 30 test episodes) reaches it, whatever the
        # rounding of the sum says.
        if smoothed[i] >= threshold - REACH_TOLERANCE:
            return i
    return None


def first_reaching(env_steps: np.ndarray, success: np.ndarray, threshold: float) -> float | None:
    """Env steps at the first epoch whose 5-epoch moving mean of test success is >= threshold
    (None if none; full windows only, as first_reaching_row)."""
    row = first_reaching_row(success, threshold)
    return None if row is None else float(env_steps[row])


@dataclass(frozen=True)
class Band:
    """A method's band over seeds after an epoch (the paper's "shadow area", per epoch)."""

    width: float
    """The mean over epochs of the std over seeds of test success (population std, as the
    figure's band); NaN with fewer than two seeds."""
    first: int | None
    last: int | None
    """The epochs it covers: after the given one, those every seed has reached."""


def band_width(curves: Sequence[tuple[np.ndarray, np.ndarray]], after_epoch: int) -> Band:
    """The band of (epochs, test success) curves, one per seed, over the epochs after
    `after_epoch` that every seed has. An epoch at which fewer than two seeds tested adds no
    width (one value has no spread to show); a repeated epoch counts by its last row."""
    common = reduce(np.intersect1d, [epochs[epochs > after_epoch] for epochs, _ in curves]) if curves else []
    if len(curves) < 2 or not len(common):
        return Band(math.nan, int(common[0]) if len(common) else None, int(common[-1]) if len(common) else None)
    at = np.stack([success[np.searchsorted(epochs, common, side="right") - 1] for epochs, success in curves])
    tested = np.isfinite(at).sum(axis=0) >= 2
    if not tested.any():
        return Band(math.nan, int(common[0]), int(common[-1]))
    widths = np.nanstd(at[:, tested], axis=0)
    return Band(float(widths.mean()), int(common[0]), int(common[-1]))
