"""What the switch did to each run, and which methods a report compares: the epoch the
switching runs switched after, a run's test success at an epoch, how long after the switch it
recovered (`Recovery`), the evaluated scores per method and the pairs of methods to test."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from d2sr.analysis.labels import display_name
from d2sr.analysis.results import ExperimentResults, Run
from d2sr.core.methods import METHODS

SOON_AFTER = 5
"""The default middle column: this many epochs after the last dense epoch."""


def last_dense_epoch(experiment: ExperimentResults) -> int | None:
    """The epoch after which the switching runs switched: seen in their metrics (the epoch
    before the first switched one; the most common where triggers differ, and report.md's first
    line names the others), else the configs' switch_epoch; None if neither says."""
    seen = Counter(r.curve.switch_epoch - 1 for r in experiment.runs if r.curve.switch_epoch is not None)
    if seen:
        return seen.most_common(1)[0][0]
    configured = Counter(int(r.train.get("switch_epoch") or 0) for r in experiment.runs)
    configured.pop(0, None)  # 0: switch only on `d2sr switch`
    return configured.most_common(1)[0][0] if configured else None


def default_epochs(experiment: ExperimentResults) -> list[int]:
    """The last epoch before the switch, SOON_AFTER epochs later, and the final epoch reached."""
    final = max(int(r.curve.epoch[-1]) for r in experiment.runs if not r.is_prefix)
    switch = last_dense_epoch(experiment)
    wanted = [] if switch is None else [switch, switch + SOON_AFTER]
    return sorted({e for e in wanted if 1 <= e <= final} | {final})


def success_at(run: Run, epoch: int) -> float | None:
    """Test success of the run's joined curve at `epoch`; None when it has not reached it or
    did not test then."""
    at = np.flatnonzero(run.curve.epoch == epoch)
    if not at.size:
        return None
    value = float(run.curve.test_success[at[-1]])
    return None if math.isnan(value) else value


REFERENCE_METHOD = "D2SR"
"""The method every other is compared against."""


THRESHOLDS = (0.5, 0.9)


def evaluated_scores(experiment: ExperimentResults) -> dict[str, list[tuple[int, float]]]:
    """(seed, evaluate success) of every evaluated run, by method name, in seed order."""
    scores: dict[str, list[tuple[int, float]]] = {}
    for label, runs in experiment.variants.items():
        found = sorted((int(r.train.get("seed", -1)), r.evaluation.success_rate) for r in runs if r.evaluation)
        if found:
            scores[display_name(label)] = found
    return scores


PAPER_METHODS = frozenset(m.paper_name for m in METHODS.values())
"""The paper's method names; any other label's name (D2SR-warmup, D2SR-plateau) is a variant beyond it."""


BEYOND_THE_PAPER_AGAINST = (REFERENCE_METHOD, "Sparse")
"""What a variant beyond the paper's methods (a label of no method, e.g. d2sr-warmup) is tested
against: the question is whether it improves on D2SR, and on the baseline D2SR must beat."""


def comparisons(names: list[str]) -> list[tuple[str, str]]:
    """(x, y) pairs to test, H1: x is better. D2SR against each other method of the paper; each
    variant beyond the paper against D2SR and Sparse, where they are there."""
    pairs = [(REFERENCE_METHOD, name) for name in names if name in PAPER_METHODS and name != REFERENCE_METHOD]
    for name in names:
        if name not in PAPER_METHODS:
            pairs += [(name, other) for other in BEYOND_THE_PAPER_AGAINST if other in names]
    return pairs


RECOVERY_THRESHOLD = 0.5
"""The test success whose 5-epoch moving mean marks a run as recovered after the switch."""


@dataclass(frozen=True)
class Recovery:
    """How long after its switch a run's 5-epoch mean test success first reached RECOVERY_THRESHOLD."""

    after_epoch: int
    """The run's own switch (the epoch after which it switched), or, for a run that never
    switched, the experiment's: the same clock for every method."""
    switched: bool
    epochs: int | None
    """Epochs after `after_epoch` until then; None if it has not."""
    env_steps: float | None
    updates: float | None
    """Learner updates after `after_epoch` until then, warm-ups included (None if not recorded)."""
    warmup_updates: float | None
    """Warm-up updates the run did in all (None if not recorded)."""
    env_steps_total: float | None
    """Env steps from the run's start until then (a branch's include its prefix's): what a run
    that switched earlier or later than another spent in all."""
    updates_total: float | None
    """Learner updates from the run's start until then, warm-ups included (None if not recorded)."""
    epochs_left: int
    """Epochs after `after_epoch` the run has."""


def recovery(run: Run, experiment_switch: int | None) -> Recovery | None:
    """A run's Recovery; None when neither it nor the experiment switched, or the run ends before."""
    c = run.curve
    after = c.switch_epoch - 1 if c.switch_epoch is not None else experiment_switch
    if after is None or not (c.epoch == after).any() or int(c.epoch[-1]) <= after:
        return None
    from d2sr.analysis.comparison import first_reaching_row

    base = int(np.flatnonzero(c.epoch == after)[-1])
    # Windows of epochs after the switch only: dense epochs above the threshold must not make a
    # run that collapsed at the switch look recovered.
    reached = first_reaching_row(c.test_success[base + 1 :], RECOVERY_THRESHOLD)
    row = None if reached is None else base + 1 + reached
    updates = updates_total = None
    if row is not None and c.updates is not None and np.isfinite(c.updates[[base, row]]).all():
        updates, updates_total = float(c.updates[row] - c.updates[base]), float(c.updates[row])
    warmups = c.warmup_updates[np.isfinite(c.warmup_updates)] if c.warmup_updates is not None else np.array([])
    return Recovery(
        after_epoch=after,
        switched=c.switch_epoch is not None,
        epochs=None if row is None else int(c.epoch[row]) - after,
        env_steps=None if row is None else float(c.env_steps[row] - c.env_steps[base]),
        updates=updates,
        warmup_updates=float(warmups[-1]) if len(warmups) else None,
        env_steps_total=None if row is None else float(c.env_steps[row]),
        updates_total=updates_total,
        epochs_left=int(c.epoch[-1]) - after,
    )
