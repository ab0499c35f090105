"""Per-actor counts of the episodes received on the wire and of the gaps in each actor's
sequence, so that a transport loss shows in ReplayStats and `d2sr status` instead of passing
silently.

A worker numbers its episodes 0, 1, 2, ... (`Episode.episode_index`) and starts again at 0 when
the supervisor restarts it, with `Episode.restarts` one higher: (restarts, episode_index) orders
the episodes of one actor id. For each episode, against the newest one seen from that actor:

- the next index of the same incarnation: in order;
- a higher index of the same incarnation: the indices skipped are gaps (sent, never received);
- a higher incarnation: its indices before this one are gaps (a new incarnation starting at 0
  has none). What a dead incarnation sent after its last received episode cannot be known;
- index 0 at or behind the newest: the sequence started over (`sequence_restarts`), as when the
  actor process itself restarts and its workers count restarts from 0 again; not a gap (a
  repeated episode 0 would read the same, but Zenoh does not repeat a put);
- any other episode at or behind the newest: `out_of_order` (repeated or reordered; Zenoh
  delivers one publisher's puts in order, so this should stay 0). It moves nothing back and does
  not reduce `gaps`: a late episode that fills a gap leaves that gap counted.

The first episode from an actor sets its baseline: what the actor sent before this replay
listened (before a replay restart, say) was never this replay's to lose. Only wire episodes
count; episodes loaded from a log (--load) do not. An episode counts once its key names the
actor it claims to come from, whether it is then stored or rejected (rejections have their own
counts): the transport delivered it.
"""

from __future__ import annotations

from dataclasses import dataclass

from d2sr.v1.replay_pb2 import ReplayStats

MAX_ACTORS = 1024
"""Actor ids tracked one by one; episodes of further ids count under OVERFLOW_ID only, so a flood
of made-up ids cannot grow the replay's memory or its stats without bound."""
OVERFLOW_ID = "*"
"""Not a possible actor id: a Zenoh key chunk of a put cannot be a wildcard."""


@dataclass
class ActorSequence:
    """What one actor id's episodes said so far (the fields of d2sr.v1.ActorCounts)."""

    episodes: int = 0
    gaps: int = 0
    restarts: int = 0
    """Incarnation of the newest episode."""
    next_index: int = 0
    """The episode_index expected next from that incarnation."""
    out_of_order: int = 0
    sequence_restarts: int = 0


class ActorLedger:
    """Counts per actor id; `count` returns the gaps an episode revealed (0 when in order)."""

    def __init__(self, max_actors: int = MAX_ACTORS) -> None:
        self.max_actors = max_actors
        self.actors: dict[str, ActorSequence] = {}

    def count(self, actor_id: str, restarts: int, index: int) -> int:
        seq = self.actors.get(actor_id)
        if seq is None:
            if len(self.actors) >= self.max_actors:
                self.actors.setdefault(OVERFLOW_ID, ActorSequence()).episodes += 1
                return 0
            # The baseline: nothing before the first episode seen is counted (see the module doc).
            self.actors[actor_id] = ActorSequence(episodes=1, restarts=restarts, next_index=index + 1)
            return 0
        seq.episodes += 1
        if actor_id == OVERFLOW_ID:
            return 0  # the overflow bucket mixes many senders: it has no sequence
        if restarts == seq.restarts and index >= seq.next_index:
            missing = index - seq.next_index
        elif restarts > seq.restarts:
            missing = index  # indices 0 .. index-1 of the new incarnation
        elif index == 0:
            seq.sequence_restarts += 1
            missing = 0
        else:
            seq.out_of_order += 1
            return 0
        seq.gaps += missing
        seq.restarts, seq.next_index = restarts, index + 1
        return missing

    def to_proto(self, out: ReplayStats) -> None:
        """Fill `out.actors`."""
        for actor_id, seq in self.actors.items():
            entry = out.actors[actor_id]
            entry.episodes = seq.episodes
            entry.gaps = seq.gaps
            entry.restarts = seq.restarts
            entry.next_index = seq.next_index
            entry.out_of_order = seq.out_of_order
            entry.sequence_restarts = seq.sequence_restarts

    @property
    def gaps(self) -> int:
        return sum(seq.gaps for seq in self.actors.values())
