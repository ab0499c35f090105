"""The random streams of a run (docs/design.md §4): each one a function of the words that tell
apart every process that draws from it, so no two runs of different seeds and no two starts
of one run share a stream, and a run can be drawn again from the settings in its own files.

Every stream is `SeedSequence([purpose, seed, slot, start, restarts, seed_stream])`: six
separate entropy words, always six. (`seed + slot` would make worker 1 of seed 0 worker 0 of
seed 1; and SeedSequence pads short entropy with zeros, so [5] and [5, 0] are one stream:
a fixed length keeps every tuple its own.)
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Purpose(IntEnum):
    """What draws from the stream: the first word, so a worker and the sampler never share one."""

    ACTOR_WORKER = 1
    """An env worker: exploration noise, training episode seeds, test episode seeds."""
    HER_SAMPLER = 2
    """The replay's sampler: episodes, steps and HER goals of every batch."""


def stream(
    purpose: Purpose, *, seed: int, start: int, seed_stream: int, slot: int = 0, restarts: int = 0
) -> np.random.SeedSequence:
    """The stream of one drawing process.

    seed: the run's seed. start: how many times the run was started before (0 fresh, 1 after the
    first resume, ...; `d2sr train` counts them in config.yaml). seed_stream: a branch's start
    epoch (0 for a run from scratch), so a branch does not draw its prefix's streams again.
    slot: the worker's slot. restarts: how often the actor's supervisor restarted that slot in
    this start."""
    words = (int(purpose), seed, slot, start, restarts, seed_stream)
    if min(words) < 0:
        raise ValueError(f"stream words must be >= 0, got {words}")
    return np.random.SeedSequence(list(words))
