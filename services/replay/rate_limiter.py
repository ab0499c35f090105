"""Reverb's SampleToInsertRatio rate limiter, counted in the learner's updates.

An insert is one episode, a sample is one batch: one learner update, whatever its size. The
target is the paper's `updates_per_episode` (40) for every batch size, so the replay needs no
batch size and paces a learner of any profile or device right. With upe = updates_per_episode
and diff = inserted_episodes * upe - sampled_batches (Reverb's definitions, in these units):

    offset   = upe * min_size_to_sample / T      (T: the env's episode length)
    min_diff = offset - error_buffer        max_diff = offset + error_buffer
    can_sample: stored >= min_size_to_sample  and  diff - 1   >= min_diff
    can_insert: stored <  min_size_to_sample  or   diff + upe <= max_diff
(an empty storage counts as below any min size: nothing can be sampled from it)

A sample request that cannot be served waits (the server holds the query); actors are told to
pause before their next episode while inserting would overshoot. Inserts are never refused:
episodes in flight when the pause flips are still accepted, so the learner catches up.

A warm-up grant (`grant_warmup(U)`, after a network reset) lets the learner take U batches beyond
the ratio: while any is left (and the minimum size is stored), sampling is always allowed and
inserting never, so actors pause; warm-up batches do not count in diff, and collection resumes at
the ratio where it stood. A grant carries the learner's number for it (`warmup_grant`), which
every batch served from then on carries too: a batch at the ratio (not a warm-up one) with the
learner's latest number tells it that grant is spent.

The learner's count is the durable one (its checkpoint keeps it), so the count of sampled
batches follows it (`follow`): each learner start sends its updates at the ratio with every
request, and the first request of a start this limiter has not seen sets `sampled_batches` to
that count (plus `frame`, 0 when the buffer continues the learner's run). A learner killed
after its checkpoint gets back the batches it lost and re-does them; a restarted replay that
reloaded the run's log keeps the debt its predecessor held instead of starting neutral.

Deadlock freedom: at any diff one side must be able to proceed, i.e. no diff may satisfy
diff < min_diff + 1 and diff > max_diff - upe at once. That holds iff
2 * error_buffer >= upe + 1; weaker settings are refused. The default error buffer is four
episodes' worth of updates plus one, 4 * upe + 1, which satisfies it with room for actors whose
episodes are in flight.
"""

from __future__ import annotations

from dataclasses import dataclass


def default_error_buffer(updates_per_episode: float) -> float:
    return 4.0 * updates_per_episode + 1.0


@dataclass
class RateLimiterStats:
    sample_waits: int = 0
    """Sample requests that could not be served at once."""
    sample_wait_s: float = 0.0
    insert_pauses: int = 0
    """Times the pause signal flipped to true."""


class SampleToInsertRatio:
    def __init__(
        self,
        updates_per_episode: float,
        min_size_to_sample: int,
        error_buffer: float | None,
        *,
        steps: int,
        enabled: bool = True,
    ) -> None:
        if steps < 1:
            raise ValueError(f"steps ({steps}) must be >= 1")
        if min_size_to_sample < 0:
            raise ValueError(f"min_size_to_sample must be >= 0, got {min_size_to_sample}")
        if enabled and not updates_per_episode > 0:
            raise ValueError(
                f"updates_per_episode must be > 0 with the rate limiter on, got {updates_per_episode} "
                "(turn the limiter off instead)"
            )
        if error_buffer is None:
            error_buffer = default_error_buffer(updates_per_episode)
        if enabled and 2.0 * error_buffer < updates_per_episode + 1:
            raise ValueError(
                f"rate limiter would deadlock: error_buffer {error_buffer:g} must be at least "
                f"(updates_per_episode + 1)/2 = ({updates_per_episode:g} + 1)/2 = {(updates_per_episode + 1) / 2:g} "
                "updates, or a sample of one batch and an insert of one episode can both be blocked"
            )
        self.updates_per_episode = float(updates_per_episode)
        self.min_size_to_sample = int(min_size_to_sample)
        self.error_buffer = float(error_buffer)
        self.steps = steps
        """T, the episode length: min_size_to_sample is in transitions. Set once the env is known."""
        self.enabled = enabled
        self.inserted_episodes = 0
        self.sampled_batches = 0
        """Batches sampled at the ratio: learner updates (warm-up ones apart)."""
        self.warmup_left = 0
        """Batches the current warm-up grant still allows."""
        self.warmup_batches = 0
        """Batches served by warm-up grants."""
        self.warmup_grant = 0
        """The learner's number of the current (or last) grant; 0: none since the start."""
        self.learner_start = 0
        """The learner start whose count `sampled_batches` follows (0: none has said)."""
        self.frame = 0
        """sampled_batches minus the learner's count, fixed at the first learner start met: 0 when
        the buffer continues that learner's run, else the count where it stood then."""
        self.stats = RateLimiterStats()
        self._paused = False

    @property
    def offset(self) -> float:
        return self.updates_per_episode * self.min_size_to_sample / self.steps

    @property
    def min_diff(self) -> float:
        return self.offset - self.error_buffer

    @property
    def max_diff(self) -> float:
        return self.offset + self.error_buffer

    @property
    def diff(self) -> float:
        return self.inserted_episodes * self.updates_per_episode - self.sampled_batches

    def can_sample(self, stored: int) -> bool:
        if stored < max(self.min_size_to_sample, 1):
            return False
        return not self.enabled or self.warmup_left > 0 or self.diff - 1 >= self.min_diff

    def can_insert(self, stored: int) -> bool:
        if stored < max(self.min_size_to_sample, 1):
            return True  # sampling is blocked by size then, so inserting must not be
        if self.warmup_left > 0:
            return False  # the learner trains on the kept buffer first
        return not self.enabled or self.diff + self.updates_per_episode <= self.max_diff

    def insert(self) -> None:
        self.inserted_episodes += 1

    def sample(self) -> bool:
        """Count one served batch; whether it was a warm-up one."""
        if self.warmup_left > 0:
            self.warmup_left -= 1
            self.warmup_batches += 1
            return True
        self.sampled_batches += 1
        return False

    def grant_warmup(self, updates: int, grant: int = 0) -> None:
        """Allow `updates` batches beyond the ratio, actors paused meanwhile (replaces what is
        left of an earlier grant); `grant` is the learner's number for it."""
        if updates < 0:
            raise ValueError(f"warm-up updates must be >= 0, got {updates}")
        self.warmup_left = int(updates)
        self.warmup_grant = int(grant)

    def restore_neutral(self, inserted_episodes: int) -> None:
        """Count `inserted_episodes` (loaded from a log) as if sampled at the target ratio, so a
        restarted replay neither floods the learner nor stalls the actors until the learner's
        first request tells the count it trained (`follow`)."""
        self.inserted_episodes = inserted_episodes
        min_episodes = self.min_size_to_sample / self.steps
        self.sampled_batches = round(max(0.0, inserted_episodes - min_episodes) * self.updates_per_episode)

    def follow(self, learner_start: int, ratio_updates: int, *, run_buffer: bool) -> int | None:
        """The first request of learner start `learner_start` (0: a learner that does not say,
        ignored) sets the count of sampled batches to its `ratio_updates` plus `frame`. The first
        start met fixes `frame`: 0 if `run_buffer` (the storage holds the run's logged episodes)
        and the learner has trained, else the count's distance to it then (a fresh learner owes
        nothing for episodes loaded before it; a fresh buffer without the log owes it nothing).
        Returns the change of the count (negative: batches given back to re-do), None where the
        request is not a new start's."""
        if learner_start == 0 or learner_start == self.learner_start:
            return None
        if self.learner_start == 0:
            self.frame = 0 if run_buffer and ratio_updates > 0 else self.sampled_batches - ratio_updates
        before = self.sampled_batches
        self.sampled_batches = max(0, ratio_updates + self.frame)
        self.learner_start = learner_start
        return self.sampled_batches - before

    def update_pause(self, stored: int) -> bool:
        """The pause signal for actors now; counts flips to true. Returns whether it flipped."""
        paused = not self.can_insert(stored)
        flipped = paused != self._paused
        if flipped and paused:
            self.stats.insert_pauses += 1
        self._paused = paused
        return flipped

    @property
    def paused(self) -> bool:
        return self._paused
