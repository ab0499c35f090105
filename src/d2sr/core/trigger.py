"""When to switch, and when to reset again: pure functions of the metrics history.

The paper switches at a fixed epoch and leaves better indicators and multiple resets to
future work (section VI-C). Here the learner can also switch when the dense phase stops
paying (`--switch-trigger plateau`), and reset again when the sparse phase stalls
(`--resets K`), by one rule:

    plateau at epoch t  <=>  best(x[t-w+1 .. t]) does not beat best(x[s .. t-w]) by more than delta

with w = `plateau_epochs`, s = the first epoch of the current segment (the run's start, or the
epoch after the last switch or reset) and x the test success (higher is better) or the mean
final distance (lower is better). A segment needs at least w + 1 epochs, so a trigger never
fires twice for one plateau nor within w epochs of the previous one. `switch_epoch` stays the
backstop: the switch happens there at the latest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

SwitchTrigger = Literal["epoch", "plateau", "command"]
PlateauIndicator = Literal["success", "distance"]
SWITCH_TRIGGERS: tuple[str, ...] = SwitchTrigger.__args__  # type: ignore[attr-defined]


@dataclass(frozen=True)
class PlateauRule:
    delta: float = 0.02
    """Smallest improvement that counts."""
    epochs: int = 10
    """Window w: epochs without such an improvement make a plateau."""
    indicator: PlateauIndicator = "success"
    """Test success (higher is better) or mean final distance (lower is better)."""

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"plateau epochs must be >= 1, got {self.epochs}")
        if not self.delta >= 0:
            raise ValueError(f"plateau delta must be >= 0, got {self.delta}")


def plateaued(values: Sequence[float], rule: PlateauRule) -> bool:
    """Whether `values` (one segment, oldest first; NaN = no test that epoch) ends on a plateau."""
    w = rule.epochs
    if len(values) < w + 1:
        return False
    sign = 1.0 if rule.indicator == "success" else -1.0
    before = [sign * v for v in values[:-w] if not math.isnan(v)]
    recent = [sign * v for v in values[-w:] if not math.isnan(v)]
    if not before or not recent:
        return False
    return max(recent) <= max(before) + rule.delta


def switch_reason(
    trigger: str, epoch: int, values: Sequence[float], rule: PlateauRule, *, min_epoch: int, switch_epoch: int
) -> str | None:
    """Why the run switches now, after `epoch` finished epochs with the indicator `values` (one
    per epoch since the start), or None. `command`: only an operator's `d2sr switch`."""
    if trigger == "command":
        return None
    if switch_epoch > 0 and epoch >= switch_epoch:
        return f"switch epoch {switch_epoch} reached" + (
            " (the plateau trigger's backstop)" if trigger == "plateau" else ""
        )
    if trigger == "plateau" and epoch >= min_epoch and plateaued(values, rule):
        return _plateau_text(values, rule, "the dense phase")
    return None


def reset_reason(values_since_last: Sequence[float], rule: PlateauRule, *, resets: int, max_resets: int) -> str | None:
    """Why the sparse phase resets again now (`values_since_last`: the indicator per epoch since
    the last switch or reset), or None once `max_resets` resets were made."""
    if resets >= max_resets or not plateaued(values_since_last, rule):
        return None
    return _plateau_text(values_since_last, rule, f"the sparse phase (reset {resets + 1} of at most {max_resets})")


def _plateau_text(values: Sequence[float], rule: PlateauRule, what: str) -> str:
    best = max if rule.indicator == "success" else min
    recent = [v for v in values[-rule.epochs :] if not math.isnan(v)]
    before = [v for v in values[: -rule.epochs] if not math.isnan(v)]
    return (
        f"{what} plateaued: test {rule.indicator} best {best(recent):.3f} in the last {rule.epochs} epochs vs "
        f"{best(before):.3f} before (needs a gain of more than {rule.delta:g})"
    )
