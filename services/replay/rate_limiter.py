"""Reverb's SampleToInsertRatio rate limiter, counted in transitions.

An insert is one episode (T transitions), a sample is one batch (B transitions). With
spi = samples per insert and diff = inserted * spi - sampled (Reverb's definitions):

    offset   = spi * min_size_to_sample
    min_diff = offset - error_buffer        max_diff = offset + error_buffer
    can_sample(B): stored >= min_size_to_sample  and  diff - B     >= min_diff
    can_insert:    stored <  min_size_to_sample  or   diff + T*spi <= max_diff
(an empty storage counts as below any min size: nothing can be sampled from it)

A sample request that cannot be served waits (the server holds the query); actors are told to
pause before their next episode while inserting would overshoot. Inserts are never refused:
episodes in flight when the pause flips are still accepted, so the learner catches up.

Deadlock freedom: at any diff one side must be able to proceed, i.e. no diff may satisfy
diff < min_diff + B and diff > max_diff - T*spi at once. That holds for every batch up to
max_batch_size iff 2 * error_buffer >= T*spi + max_batch_size; weaker settings are refused.
The default error buffer is 4 episodes' worth of samples plus one largest batch,
4*T*spi + max_batch_size, which satisfies it with room for actors whose episodes are in flight.
"""

from __future__ import annotations

from dataclasses import dataclass


def default_error_buffer(steps: int, samples_per_insert: float, max_batch_size: int) -> float:
    return 4.0 * steps * samples_per_insert + max_batch_size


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
        samples_per_insert: float,
        min_size_to_sample: int,
        error_buffer: float | None,
        *,
        steps: int,
        max_batch_size: int,
        enabled: bool = True,
    ) -> None:
        if steps < 1 or max_batch_size < 1:
            raise ValueError(f"steps ({steps}) and max_batch_size ({max_batch_size}) must be >= 1")
        if min_size_to_sample < 0:
            raise ValueError(f"min_size_to_sample must be >= 0, got {min_size_to_sample}")
        if enabled and not samples_per_insert > 0:
            raise ValueError(
                f"samples_per_insert must be > 0 with the rate limiter on, got {samples_per_insert} "
                "(turn the limiter off instead)"
            )
        if error_buffer is None:
            error_buffer = default_error_buffer(steps, samples_per_insert, max_batch_size)
        if enabled and 2.0 * error_buffer < steps * samples_per_insert + max_batch_size:
            raise ValueError(
                f"rate limiter would deadlock: error_buffer {error_buffer:g} must be at least "
                f"(T*samples_per_insert + max_batch_size)/2 = ({steps} * {samples_per_insert:g} + {max_batch_size})/2 "
                f"= {(steps * samples_per_insert + max_batch_size) / 2:g} sampled transitions, or a sample of "
                f"{max_batch_size} and an insert of {steps} transitions can both be blocked"
            )
        self.samples_per_insert = float(samples_per_insert)
        self.min_size_to_sample = int(min_size_to_sample)
        self.error_buffer = float(error_buffer)
        self.steps = steps
        self.max_batch_size = max_batch_size
        self.enabled = enabled
        offset = self.samples_per_insert * self.min_size_to_sample
        self.min_diff = offset - self.error_buffer
        self.max_diff = offset + self.error_buffer
        self.inserted = 0
        self.sampled = 0
        self.stats = RateLimiterStats()
        self._paused = False

    @property
    def diff(self) -> float:
        return self.inserted * self.samples_per_insert - self.sampled

    def can_sample(self, batch_size: int, stored: int) -> bool:
        if stored < max(self.min_size_to_sample, 1):
            return False
        return not self.enabled or self.diff - batch_size >= self.min_diff

    def can_insert(self, stored: int) -> bool:
        if not self.enabled or stored < max(self.min_size_to_sample, 1):
            return True  # sampling is blocked by size then, so inserting must not be
        return self.diff + self.steps * self.samples_per_insert <= self.max_diff

    def insert(self, transitions: int) -> None:
        self.inserted += transitions

    def sample(self, transitions: int) -> None:
        self.sampled += transitions

    def restore_neutral(self, inserted: int) -> None:
        """Count `inserted` transitions (loaded from a log) as if sampled at the target ratio,
        so a restarted replay neither floods the learner nor stalls the actors."""
        self.inserted = inserted
        self.sampled = round(max(0, inserted - self.min_size_to_sample) * self.samples_per_insert)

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
