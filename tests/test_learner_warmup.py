"""Unit tests of the warm-ups after a reset (services/learner/warmup.py): the ledger of what is
owed and lost, and what is asked for again."""

from __future__ import annotations

from d2sr.core.transport import TransportError
from d2sr.learner.warmup import WarmupLedger, Warmups
from d2sr.v1.replay_pb2 import ReplayStats


def test_the_warmup_ledger_ends_a_spent_grants_debt_and_keeps_an_unserved_one() -> None:
    """What the learner still owes itself of a warm-up is asked for again at a resume: it must be
    the part the replay never served, not batches the replay served and the wire lost (else a
    resume long after the reset pauses the actors for them)."""
    ledger = WarmupLedger()
    grant = ledger.next_grant()
    ledger.granted(grant, 5)
    assert [ledger.count_batch(True, grant) for _ in range(3)] == [0, 0, 0]  # two of five lost on the way
    assert (ledger.owed, ledger.updates) == (2, 3)
    assert ledger.count_batch(False, 0) == 0 and ledger.owed == 2  # a replay without the grant
    assert ledger.count_batch(False, grant) == 2  # the replay's grant is spent: the two were lost
    assert (ledger.owed, ledger.lost) == (0, 2)
    assert ledger.count_batch(True, grant) == 0  # one overtaken on the way after all: not lost
    assert (ledger.owed, ledger.lost, ledger.updates) == (0, 1, 4)
    assert ledger.count_batch(False, grant) == 0  # no debt, nothing more lost

    # A grant cut short by a stop keeps its debt, through the checkpoint; the next grant is numbered anew.
    second = ledger.next_grant()
    ledger.granted(second, 4)
    ledger.count_batch(True, second)
    resumed = WarmupLedger.from_checkpoint({"warmup": ledger.state_dict()})
    assert (resumed.grant, resumed.owed, resumed.lost) == (2, 3, 1) and second == 2
    assert resumed.count_batch(False, second - 1) == 0 and resumed.owed == 3  # an older grant's batch


class FakeWarmupReplay:
    def __init__(self, *answers: bool) -> None:
        self.answers = list(answers)
        self.asked: list[tuple[int, int]] = []

    def request_warmup(self, updates: int, grant: int) -> ReplayStats:
        self.asked.append((updates, grant))
        if not self.answers.pop(0):
            raise TransportError("no answer on d2sr/x/replay/warmup")
        return ReplayStats()


def test_warmups_ask_for_the_rest_of_a_cut_short_grant_and_owe_nothing_when_refused() -> None:
    replay = FakeWarmupReplay(True, True, False)
    warmups = Warmups(5, WarmupLedger(), replay.request_warmup)
    assert warmups.after_reset() == ", warm-up of 5 updates" and warmups.ledger.owed == 5
    for _ in range(2):
        warmups.count_batch(True, 1)
    assert warmups.status() == "; warm-up: 3 updates owed"
    warmups.resume("the restart")  # a fresh replay: the rest, under a grant of its own
    assert replay.asked == [(5, 1), (3, 2)] and (warmups.ledger.grant, warmups.ledger.owed) == (2, 3)
    assert warmups.after_reset() == ", warm-up not granted" and warmups.ledger.owed == 0
    assert replay.asked[-1] == (5, 3) and warmups.ledger.grant == 2  # a grant refused is not numbered
    warmups.resume("the replay's restart")  # nothing owed: nothing asked
    assert len(replay.asked) == 3 and warmups.status() == ""
    assert Warmups(0, WarmupLedger(), replay.request_warmup).after_reset() == ""  # no warm-up set: none asked
