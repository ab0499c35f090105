"""The switch and reset triggers on hand-made and recorded curves (services/learner/trigger.py)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from d2sr.core.trigger import PlateauRule, plateaued, reset_reason, switch_reason

RECORDED = Path(__file__).parent / "fixtures" / "curves" / "fetchpush-dense-r3-prefix.csv"
RULE = PlateauRule(delta=0.02, epochs=10)


def first_switch(
    values: list[float], rule: PlateauRule = RULE, *, min_epoch: int = 0, switch_epoch: int = 0
) -> int | None:
    """The epoch at whose end the learner would switch, feeding the history one epoch at a time."""
    for epoch in range(1, len(values) + 1):
        if switch_reason("plateau", epoch, values[:epoch], rule, min_epoch=min_epoch, switch_epoch=switch_epoch):
            return epoch
    return None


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
