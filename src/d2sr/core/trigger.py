"""When to switch, and when to reset again: pure functions of the metrics history.

The paper switches at a fixed epoch and leaves better indicators and multiple resets to
future work (section VI-C). Here the learner can also switch when the dense phase stops
paying (`--switch-trigger plateau`) or once the buffer holds enough useful episodes
(`--switch-trigger samples`), and reset again when the sparse phase stalls (`--resets K`).

The plateau rule:

    plateau at epoch t  <=>  best(x[t-w+1 .. t]) does not beat best(x[s .. t-w]) by more than delta

with w = `plateau_epochs`, s = the first epoch of the current segment (the run's start, or the
epoch after the last switch or reset) and x the test success (higher is better) or the mean
final distance (lower is better), smoothed by a trailing moving mean over `plateau_smooth`
epochs within the segment (1: each epoch's own value). A segment needs at least w + 1 epochs,
so a trigger never fires twice for one plateau nor within w epochs of the previous one.

The samples rule: switch once the episodes the dense phase inserted include at least N that
moved the object (or reached the goal), the replay's sample-quality indicators
(`services/replay/quality.py`). Neither rule switches before `min_switch_epoch`;
`switch_epoch` stays the backstop of both: the switch happens there at the latest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

SwitchTrigger = Literal["epoch", "plateau", "samples", "command"]
PlateauIndicator = Literal["success", "distance"]
SamplesKind = Literal["moved", "reached"]
SWITCH_TRIGGERS: tuple[str, ...] = SwitchTrigger.__args__  # type: ignore[attr-defined]
BACKSTOPPED_TRIGGERS: tuple[str, ...] = ("plateau", "samples")
"""The triggers that wait for `min_switch_epoch` and that `switch_epoch` backs up."""

DEFAULT_SWITCH_SAMPLES = 300
"""The samples trigger's N by default (`--switch-samples`): 300 episodes that moved the object.
Why 300: docs/design.md, "The samples trigger's default"."""


@dataclass(frozen=True)
class PlateauRule:
    delta: float = 0.02
    """Smallest improvement that counts."""
    epochs: int = 10
    """Window w: epochs without such an improvement make a plateau."""
    indicator: PlateauIndicator = "success"
    """Test success (higher is better) or mean final distance (lower is better)."""
    smooth: int = 1
    """Judge the trailing moving mean over this many epochs (1: each epoch's value)."""

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"plateau epochs must be >= 1, got {self.epochs}")
        if not self.delta >= 0:
            raise ValueError(f"plateau delta must be >= 0, got {self.delta}")
        if self.smooth < 1:
            raise ValueError(f"plateau smoothing must be >= 1 epoch, got {self.smooth}")


@dataclass(frozen=True)
class SamplesRule:
    count: int = DEFAULT_SWITCH_SAMPLES
    """Episodes of `kind` the dense phase must have inserted."""
    kind: SamplesKind = "moved"
    """`moved`: the object moved; `reached`: the episode ended at the goal."""

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"switch samples must be >= 1, got {self.count}")


def smoothed(values: Sequence[float], k: int) -> list[float]:
    """The trailing moving mean over k epochs, NaN epochs left out: NaN where all k are, and for
    the first k - 1 epochs (a shorter window would let one early outlier set the best)."""
    if k <= 1:
        return list(values)
    out = []
    for i in range(len(values)):
        window = [v for v in values[max(0, i - k + 1) : i + 1] if not math.isnan(v)]
        out.append(sum(window) / len(window) if window and i >= k - 1 else math.nan)
    return out


def plateaued(values: Sequence[float], rule: PlateauRule) -> bool:
    """Whether `values` (one segment, oldest first; NaN = no test that epoch) ends on a plateau."""
    w = rule.epochs
    if len(values) < w + 1:
        return False
    values = smoothed(values, rule.smooth)
    sign = 1.0 if rule.indicator == "success" else -1.0
    before = [sign * v for v in values[:-w] if not math.isnan(v)]
    recent = [sign * v for v in values[-w:] if not math.isnan(v)]
    if not before or not recent:
        return False
    return max(recent) <= max(before) + rule.delta


def switch_reason(
    trigger: str,
    epoch: int,
    values: Sequence[float],
    rule: PlateauRule,
    *,
    min_epoch: int,
    switch_epoch: int,
    samples: SamplesRule | None = None,
    stored: int | None = None,
) -> str | None:
    """Why the run switches now, after `epoch` finished epochs with the indicator `values` (one
    per epoch since the start), or None. `stored`: the episodes of `samples.kind` the dense
    phase inserted so far (None: not known yet). `command`: only an operator's `d2sr switch`."""
    if trigger == "command":
        return None
    if switch_epoch > 0 and epoch >= switch_epoch:
        backstop = f" (the {trigger} trigger's backstop)" if trigger in BACKSTOPPED_TRIGGERS else ""
        return f"switch epoch {switch_epoch} reached{backstop}"
    if epoch < min_epoch:
        return None
    if trigger == "plateau" and plateaued(values, rule):
        return _plateau_text(values, rule, "the dense phase")
    if trigger == "samples" and samples is not None and stored is not None and stored >= samples.count:
        what = "moved the object" if samples.kind == "moved" else "reached the goal"
        return f"the dense phase stored {stored} episodes that {what} (--switch-samples {samples.count})"
    return None


def reset_reason(values_since_last: Sequence[float], rule: PlateauRule, *, resets: int, max_resets: int) -> str | None:
    """Why the sparse phase resets again now (`values_since_last`: the indicator per epoch since
    the last switch or reset), or None once `max_resets` resets were made."""
    if resets >= max_resets or not plateaued(values_since_last, rule):
        return None
    return _plateau_text(values_since_last, rule, f"the sparse phase (reset {resets + 1} of at most {max_resets})")


def _plateau_text(values: Sequence[float], rule: PlateauRule, what: str) -> str:
    values = smoothed(values, rule.smooth)
    best = max if rule.indicator == "success" else min
    recent = [v for v in values[-rule.epochs :] if not math.isnan(v)]
    before = [v for v in values[: -rule.epochs] if not math.isnan(v)]
    mean = f" ({rule.smooth}-epoch mean)" if rule.smooth > 1 else ""
    return (
        f"{what} plateaued: test {rule.indicator}{mean} best {best(recent):.3f} in the last {rule.epochs} epochs vs "
        f"{best(before):.3f} before (needs a gain of more than {rule.delta:g})"
    )
