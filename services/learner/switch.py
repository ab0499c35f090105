"""The D2SR switch, the paper's core, in one place.

At the switch (automatic at `switch_epoch`, or an operator's `switch` command), in order:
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
from collections.abc import Callable
from dataclasses import dataclass

from d2sr.core.methods import SPARSE, Method, phase_name
from d2sr.core.transport import TransportError
from d2sr.learner.feeder import Feeder
from d2sr.learner.progress import Progress
from d2sr.learner.td3 import TD3
from d2sr.v1.replay_pb2 import ReplayStats

log = logging.getLogger(__name__)

SetPhaseFn = Callable[[int, bool], ReplayStats]
"""(phase, recompute) -> the replay's acknowledgement; raises TransportError if none comes."""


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
    warmed = ""
    if method.reset:
        td3.reset()
        progress.resets += 1
        if warm_up is not None:
            warmed = warm_up()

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
