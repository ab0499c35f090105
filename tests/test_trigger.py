"""The switch and reset triggers on hand-made and recorded curves and counts (d2sr.core.trigger)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from d2sr.core.trigger import (
    DEFAULT_SWITCH_SAMPLES,
    PlateauRule,
    SamplesRule,
    plateaued,
    reset_reason,
    smoothed,
    switch_reason,
)

RECORDED = Path(__file__).parent / "fixtures" / "curves" / "fetchpush-dense-r3-prefix.csv"
RECORDED_COUNTS = Path(__file__).parent / "fixtures" / "curves" / "push-120-prefix-s1-quality.csv"
"""Cumulative sample-quality counts per epoch of push-120's dense prefix of seed 1 (its episode log)."""
RULE = PlateauRule(delta=0.02, epochs=10)


def first_switch(
    values: list[float], rule: PlateauRule = RULE, *, min_epoch: int = 0, switch_epoch: int = 0
) -> int | None:
    """The epoch at whose end the learner would switch, feeding the history one epoch at a time."""
    for epoch in range(1, len(values) + 1):
        if switch_reason("plateau", epoch, values[:epoch], rule, min_epoch=min_epoch, switch_epoch=switch_epoch):
            return epoch
    return None


def recorded_counts() -> dict[str, list[int]]:
    with open(RECORDED_COUNTS, newline="") as f:
        rows = list(csv.DictReader(f))
    return {kind: [int(row[f"{kind}_episodes"]) for row in rows] for kind in ("moved", "reached")}


def first_samples_switch(
    counts: list[int], rule: SamplesRule, *, min_epoch: int = 0, switch_epoch: int = 0
) -> int | None:
    """The epoch at whose end the samples trigger switches, given the counts at each epoch's end."""
    for epoch, stored in enumerate(counts, start=1):
        if switch_reason(
            "samples", epoch, [0.0] * epoch, RULE, min_epoch=min_epoch, switch_epoch=switch_epoch,
            samples=rule, stored=stored,
        ):  # fmt: skip
            return epoch
    return None


def test_samples_trigger_fires_at_n_on_recorded_counts_never_before_the_minimum() -> None:
    counts = recorded_counts()
    moved = counts["moved"]
    at = next(epoch for epoch, n in enumerate(moved, start=1) if n >= 100)
    assert moved[at - 2] < 100 <= moved[at - 1]
    assert first_samples_switch(moved, SamplesRule(100, "moved")) == at
    assert first_samples_switch(moved, SamplesRule(100, "moved"), min_epoch=at + 5) == at + 5
    # The default: about what this prefix had stored at the paper-protocol switch after epoch 40
    # (308), so on this seed the trigger switches where the paper's protocol does, give or take one.
    assert moved[39] == 308 and first_samples_switch(moved, SamplesRule()) == 39
    # Goal-reaching episodes are rarer in a dense phase: the same N is not met within 40 epochs.
    assert first_samples_switch(counts["reached"], SamplesRule(DEFAULT_SWITCH_SAMPLES, "reached")) is None
    reason = switch_reason(
        "samples", 12, [0.0] * 12, RULE, min_epoch=0, switch_epoch=0, samples=SamplesRule(100), stored=120
    )
    assert reason == "the dense phase stored 120 episodes that moved the object (--switch-samples 100)"


def test_samples_trigger_has_the_switch_epoch_as_backstop_and_waits_for_counts() -> None:
    rule = SamplesRule(10_000, "moved")
    reason = switch_reason("samples", 40, [0.0] * 40, RULE, min_epoch=0, switch_epoch=40, samples=rule, stored=5)
    assert reason == "switch epoch 40 reached (the samples trigger's backstop)"
    assert switch_reason("samples", 9, [0.0] * 9, RULE, min_epoch=0, switch_epoch=40, samples=rule, stored=None) is None
    with pytest.raises(ValueError, match="switch samples"):
        SamplesRule(0)


def test_plateau_smoothing_looks_past_one_lucky_epoch() -> None:
    """A lucky test at epoch 3, then a real rise: each epoch's own value calls it a plateau at
    epoch 7; a 3-epoch moving mean sees the rise and never does."""
    values = [0.0, 0.0, 0.4, 0.0, 0.1, 0.1, 0.2, 0.2, 0.3, 0.3, 0.4, 0.4, 0.5, 0.5, 0.6, 0.6]
    assert first_switch(values, PlateauRule(0.02, 4)) == 7
    assert first_switch(values, PlateauRule(0.02, 4, smooth=3)) is None
    means = smoothed([0.0, math.nan, 0.3, 0.6], 2)
    assert math.isnan(means[0]) and means[1:] == [0.0, 0.3, pytest.approx(0.45)]  # a full window from epoch 2
    assert math.isnan(smoothed([math.nan, math.nan], 2)[1])
    reason = switch_reason("plateau", 13, [0.2] * 13, PlateauRule(0.02, 10, smooth=3), min_epoch=0, switch_epoch=0)
    assert reason is not None and "(3-epoch mean)" in reason


def test_rising_curve_never_plateaus_and_flat_curve_does_after_the_window() -> None:
    rising = [0.1 * i for i in range(11)] + [1.0] * 3
    assert first_switch(rising[:11]) is None  # improves every epoch
    # A flat start: the first w+1 epochs are needed before the window can be compared with anything.
    flat = [0.0] * 15
    assert first_switch(flat) == RULE.epochs + 1


def test_gains_up_to_delta_do_not_count() -> None:
    values = [0.5] + [0.52] * 10  # +0.02 is not more than delta
    assert plateaued(values, RULE)
    assert not plateaued([0.5] + [0.53] * 10, RULE)


def test_recorded_fetchpush_dense_curve_fires_when_the_peak_leaves_the_window() -> None:
    with open(RECORDED, newline="") as f:
        success = [float(row["test_success"]) for row in csv.DictReader(f)]
    peak = success.index(max(success)) + 1  # epoch 7: 0.3, never beaten afterwards
    assert max(success) == 0.3 and peak == 7
    assert first_switch(success) == peak + RULE.epochs  # the first window that starts after the peak
    assert first_switch(success, min_epoch=18) == 18  # never before the minimum
    assert first_switch(success, PlateauRule(delta=0.02, epochs=20)) is None  # too short for that window


def test_distance_indicator_is_lower_is_better() -> None:
    rule = PlateauRule(delta=0.01, epochs=3, indicator="distance")
    assert not plateaued([0.30, 0.25, 0.20, 0.15], rule)  # still falling
    assert plateaued([0.30, 0.20, 0.21, 0.20, 0.199], rule)  # 0.199 is within 0.01 of 0.20
    assert plateaued([0.2, math.nan, 0.3, 0.25, 0.22], rule)  # NaN epochs (no test) are skipped


def test_switch_epoch_is_the_backstop_and_command_never_fires() -> None:
    rising = [0.05 * i for i in range(40)]
    assert first_switch(rising, switch_epoch=30) == 30
    reason = switch_reason("plateau", 30, rising[:30], RULE, min_epoch=0, switch_epoch=30)
    assert reason is not None and "backstop" in reason
    assert switch_reason("epoch", 30, rising[:30], RULE, min_epoch=0, switch_epoch=30) == "switch epoch 30 reached"
    assert switch_reason("epoch", 29, [0.0] * 29, RULE, min_epoch=0, switch_epoch=30) is None  # no plateau rule
    assert switch_reason("command", 99, [0.0] * 99, RULE, min_epoch=0, switch_epoch=30) is None


def test_resets_stop_at_the_maximum_and_need_a_fresh_window() -> None:
    stalled = [0.0] * 11
    reason = reset_reason(stalled, RULE, resets=1, max_resets=3)
    assert reason is not None and "reset 2 of at most 3" in reason
    assert reset_reason(stalled, RULE, resets=3, max_resets=3) is None
    assert reset_reason(stalled[:10], RULE, resets=1, max_resets=3) is None  # within w epochs of the last one
    assert reset_reason([0.0] + [0.4] * 10, RULE, resets=1, max_resets=3) is None  # learning: no reset


def test_rule_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="plateau epochs"):
        PlateauRule(epochs=0)
    with pytest.raises(ValueError, match="delta"):
        PlateauRule(delta=-0.1)
    with pytest.raises(ValueError, match="smoothing"):
        PlateauRule(smooth=0)
