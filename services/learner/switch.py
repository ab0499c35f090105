"""The D2SR switch, the paper's core, in one place: when it happens and when the networks
reset again (`Schedule`), and what the switch does (`switch_to_sparse`) and the reset
(`reset_networks`, the switch's and each repeated one's).

At the switch (when a trigger says so, or on an operator's `switch` command), in order:
  1. the replay's reward phase becomes sparse (SetPhase; with `recompute` every stored
     transition is rewarded sparsely, else old episodes keep their dense reward), and the
     learner waits for the replay's acknowledgement;
  2. prefetched batches of the dense phase are dropped, and only sparse ones accepted from
     then on;
  3. the last weights of the dense phase are published, so the broadcasts just before and
     just after the reset are adjacent (no update between them) and can be compared;
  4. what the method resets is reset: actor, both critics, both targets, both optimizers,
     freshly initialised (the replay buffer and the observation/goal normalisers are kept),
     and, with `--reset-warmup-updates U`, the replay is asked for U warm-up updates: the
     learner trains on the kept buffer while the actors pause (beyond the paper);
  5. new weights (phase sparse) are published at once.
The TD target clip needs no step here: each batch row says which reward produced it
(SampleBatch.reward_phase) and is clipped to that reward's range (d2sr.core.target_clip).
It runs on the training thread, between two updates, so it never races an update.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

from d2sr.core.config import SwitchSettings
from d2sr.core.methods import DENSE, SPARSE, Method, phase_name
from d2sr.core.transport import TransportError
from d2sr.core.trigger import PlateauRule, SamplesRule, reset_reason, switch_reason
from d2sr.learner.feeder import Feeder
from d2sr.learner.progress import Progress
from d2sr.learner.td3 import TD3
from d2sr.v1.replay_pb2 import ReplayStats

log = logging.getLogger(__name__)

SetPhaseFn = Callable[[int, bool], ReplayStats]
"""(phase, recompute) -> the replay's acknowledgement; raises TransportError if none comes."""
AUTO_SWITCH_RETRY_S = 5.0
"""An automatic switch the replay did not acknowledge is tried again after this long."""


@dataclass(frozen=True)
class SwitchResult:
    ok: bool
    message: str
    reset_done: bool = False


def refusal(method: Method, progress: Progress) -> str | None:
    """Why a switch would change nothing now, or None if it would switch."""
    if not method.switches:
        return f"method {method.name!r} ({method.paper_name}) never switches its reward; nothing changed"
    if progress.switched:
        return (
            f"already switched to the sparse reward (at update {progress.switch_updates}); "
            "a second switch changes nothing"
        )
    return None


def switch_to_sparse(
    method: Method,
    progress: Progress,
    td3: TD3,
    feeder: Feeder,
    set_phase: SetPhaseFn,
    publish_weights: Callable[[], None],
    warm_up: Callable[[], str] | None = None,
) -> SwitchResult:
    """Switch the run to the sparse reward as `method` prescribes; see the module docstring."""
    reason = refusal(method, progress)
    if reason is not None:
        return SwitchResult(False, reason)

    # 1. The replay first: until it acknowledges, nothing here has changed.
    try:
        ack = set_phase(SPARSE, method.recompute)
    except TransportError as err:
        return SwitchResult(False, f"the replay did not acknowledge SetPhase(sparse): {err}; nothing changed")
    if ack.phase != SPARSE:
        return SwitchResult(False, f"the replay answered SetPhase(sparse) with phase {phase_name(ack.phase)}")

    # 2. Batches drawn before the replay changed phase are dense: never train on them now. At
    #    once, before the warm-up is asked for: a warm-up batch the replay serves straight away
    #    would otherwise meet a feeder still expecting dense ones, and be dropped.
    dropped = feeder.expect(SPARSE, ack.phase_epoch)

    # 3. The dense phase's last weights: whoever watches the broadcasts sees what the reset
    #    changed (the networks) and what it kept (the normalisers), with nothing in between.
    publish_weights()

    # 4. The reset: fresh networks and optimizers; buffer and normalisers stay. The warm-up is
    #    asked for before the new weights go out, so actors pause before they collect with them.
    warmed = reset_networks(progress, td3, warm_up) if method.reset else ""

    progress.phase = SPARSE
    progress.switched = True
    progress.switch_updates = progress.updates
    progress.segment_start = progress.epoch  # the triggers look at the sparse phase from here on

    # 5. Actors collect with the new (reset) policy and tag episodes sparse from now on.
    publish_weights()
    message = (
        f"switched to sparse at update {progress.updates}, epoch {progress.epoch}: replay phase_epoch "
        f"{ack.phase_epoch}, recompute={method.recompute}, reset={method.reset}, {dropped} prefetched batches dropped"
        f"{warmed}"
    )
    log.info("%s", message)
    return SwitchResult(True, message, reset_done=method.reset)


def reset_networks(progress: Progress, td3: TD3, warm_up: Callable[[], str] | None = None) -> str:
    """The reset, the switch's and each repeated one alike: fresh networks and optimizers (the
    buffer, the normalisers and the rewards stay), a new segment for the triggers, then the
    warm-up asked for; what the warm-up did, for the log line ("" without one)."""
    td3.reset()
    progress.resets += 1
    progress.segment_start = progress.epoch
    return warm_up() if warm_up is not None else ""


@dataclass(frozen=True)
class Due:
    """What a trigger says the run does now, and why."""

    action: Literal["switch", "reset"]
    reason: str


class Schedule:
    """When the run switches and when it resets again (docs/design.md §2, "When" and "Repeated
    resets"): the rules of `d2sr.core.trigger` judged on the run's counters, at each epoch's end
    and, for a switch due between two of them, retried at most every `AUTO_SWITCH_RETRY_S`.
    Pure but for the clock it is given."""

    def __init__(self, cfg: SwitchSettings, run_method: Method) -> None:
        self.method = run_method
        self.trigger = cfg.switch_trigger
        self.min_switch_epoch = cfg.min_switch_epoch
        self.switch_epoch = cfg.switch_epoch
        self.max_resets = cfg.resets
        self.plateau = PlateauRule(cfg.plateau_delta, cfg.plateau_epochs, cfg.plateau_indicator, cfg.plateau_smooth)
        self.reset_plateau = replace(self.plateau, epochs=cfg.reset_plateau_epochs or cfg.plateau_epochs)
        self.samples = SamplesRule(cfg.switch_samples, cfg.switch_samples_kind)
        self._samples_at_epoch_end: int | None = None
        """The samples trigger's count at the last epoch's end: it is judged there, as the others are."""
        self._last_switch_try = -math.inf

    def at_epoch_end(self, progress: Progress, now: float) -> Due | None:
        """What fires as epoch `progress.epoch` ends: the switch if a trigger says so, else a repeated
        reset if the sparse phase plateaued, else nothing. `now`: the monotonic clock, from which a
        switch the replay does not acknowledge is retried (`switch_retry`)."""
        self._samples_at_epoch_end = progress.quality.count(self.samples.kind, DENSE)
        reason = self._switch_due(progress)
        if reason is not None:
            self._last_switch_try = now
            return Due("switch", reason)
        if not (progress.switched and self.method.reset):
            return None
        reason = reset_reason(
            self._indicator(progress), self.reset_plateau, resets=progress.resets, max_resets=self.max_resets
        )
        return None if reason is None else Due("reset", reason)

    def switch_retry(self, progress: Progress, now: float) -> str | None:
        """Why to switch between two epoch ends (a branch starting at its switch epoch, or a switch
        the replay did not acknowledge, retried), at most once every `AUTO_SWITCH_RETRY_S`; or None."""
        reason = self._switch_due(progress)
        if reason is None or now - self._last_switch_try < AUTO_SWITCH_RETRY_S:
            return None
        self._last_switch_try = now
        return reason

    def _switch_due(self, progress: Progress) -> str | None:
        """Why the run should switch now (the trigger's reason), or None."""
        if not self.method.switches or progress.switched:
            return None
        return switch_reason(
            self.trigger,
            progress.epoch,
            self._indicator(progress),
            self.plateau,
            min_epoch=self.min_switch_epoch,
            switch_epoch=self.switch_epoch,
            samples=self.samples,
            stored=self._samples_at_epoch_end,
        )

    def _indicator(self, progress: Progress) -> list[float]:
        """The plateau indicator of every epoch of the current segment."""
        history = progress.success_history if self.plateau.indicator == "success" else progress.distance_history
        return history[progress.segment_start :]
