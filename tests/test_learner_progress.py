"""Unit tests of the learner's counters (services/learner/progress.py): episodes relative to the
start, the epoch's sample-quality columns, epochs counted from after the replay's prefill."""

from __future__ import annotations

import pytest

from d2sr.core.methods import DENSE, SPARSE
from d2sr.learner.progress import Progress
from d2sr.v1.replay_pb2 import PhaseQuality


def test_progress_counts_episodes_relative_to_the_start() -> None:
    p = Progress(phase=DENSE, episodes=100, env_steps=5000)  # from a checkpoint
    p.rebase(40, 2000)  # what the replay held when this learner started
    p.observe_replay(45, 2250)
    assert (p.episodes, p.env_steps) == (105, 5250)
    p.observe_replay(44, 2200)  # a batch from an earlier in-flight query: not counted twice
    p.observe_replay(46, 2300)
    assert (p.episodes, p.env_steps) == (106, 5300)
    p.observe_replay(2, 100)  # the replay restarted: count from its new totals
    p.observe_replay(5, 250)
    assert (p.episodes, p.env_steps) == (109, 5450)


def test_epoch_quality_counts_from_the_first_counts_seen_and_survives_a_checkpoint() -> None:
    """A branch's replay has loaded its prefix's episodes: the epoch columns count from there on,
    the running totals are the replay's; the base is checkpointed, the counts are not."""
    progress = Progress(phase=DENSE)
    progress.observe_quality([PhaseQuality(phase=DENSE, episodes=2000, moved=308, reached=106)])  # type: ignore[arg-type]
    assert (progress.moved_at_epoch, progress.reached_at_epoch) == (308, 106)
    progress.observe_quality([])  # a batch from a replay that says nothing keeps the last counts
    progress.observe_quality(
        [
            PhaseQuality(phase=DENSE, episodes=2000, moved=308, reached=106),  # type: ignore[arg-type]
            PhaseQuality(phase=SPARSE, episodes=50, moved=9, reached=4),  # type: ignore[arg-type]
        ]
    )
    assert progress.quality.count("moved", DENSE) == 308 and progress.quality.count("moved") == 317
    assert progress.epoch_quality() == {
        "moved_episodes": 317, "reached_episodes": 110, "epoch_moved": 9, "epoch_reached": 4,
    }  # fmt: skip
    resumed = Progress.from_state(progress.state_dict())
    assert (resumed.moved_at_epoch, resumed.reached_at_epoch) == (317, 110) and resumed.quality.count("moved") == 0


def test_epoch_quality_after_a_replay_restarted_without_its_log_counts_what_it_stored_since(
    caplog: pytest.LogCaptureFixture,
) -> None:
    progress = Progress(phase=DENSE)
    progress.observe_quality([PhaseQuality(phase=DENSE, episodes=500, moved=80, reached=30)])  # type: ignore[arg-type]
    # A fresh replay (no log to reload) has 40 episodes by the epoch's end, 6 of them moved.
    progress.observe_quality([PhaseQuality(phase=DENSE, episodes=40, moved=6, reached=2)])  # type: ignore[arg-type]
    assert progress.epoch_quality() == {
        "moved_episodes": 6, "reached_episodes": 2, "epoch_moved": 6, "epoch_reached": 2,
    }  # fmt: skip
    assert "restarted without its episode log" in caplog.text
    progress.observe_quality([PhaseQuality(phase=DENSE, episodes=90, moved=13, reached=5)])  # type: ignore[arg-type]
    assert progress.epoch_quality()["epoch_moved"] == 7  # and from there on as before


def test_epochs_count_from_after_the_replays_prefill() -> None:
    """The replay serves no batch before it holds its minimum size, and the rate limiter owes
    those episodes no updates: epoch 1 is `episodes_per_epoch` episodes after them, so every
    epoch trains (10-episode FetchReach epochs once ended two epochs on one update)."""
    progress = Progress(phase=DENSE)
    assert progress.start_prefill(min_size_to_sample=1000, stored_transitions=0, episode_steps=50) == 20
    ended = []
    for episode in range(1, 41):
        progress.episodes = episode
        while progress.epoch_done(episodes_per_epoch=10):
            progress.epoch += 1
            ended.append(episode)
    assert ended == [30, 40]
    # A replay that already holds some (started before this learner) needs fewer; one at its
    # minimum size none; a size that is not a whole number of episodes rounds up.
    assert progress.start_prefill(1000, 600, 50) == 8 and progress.start_prefill(1000, 1000, 50) == 0
    assert progress.start_prefill(1001, 0, 50) == 21
    # A checkpoint from before the prefill was counted resumes with its epochs as they were.
    old = {k: v for k, v in Progress(phase=DENSE, episodes=25, epoch=2).state_dict().items() if k != "prefill_episodes"}
    resumed = Progress.from_state(old)
    assert (
        resumed.prefill_episodes == 0
        and not resumed.epoch_done(10)
        and Progress.from_state({**old, "episodes": 30}).epoch_done(10)
    )


def test_a_resumed_learner_counts_what_the_replay_stored_after_its_checkpoint_and_redoes_its_updates() -> None:
    """Killed after its checkpoint, the learner lost the updates since; the replay kept the
    episodes. The next start counts them (the run's env steps) and ends no epoch before their
    updates, and the warm-up still owed, are trained again."""
    run = Progress(phase=DENSE, prefill_episodes=2)
    run.catch_up(2, 100, 40.0, owed=0)  # a fresh run: the prefill is not counted
    run.observe_replay(52, 2600)
    run.updates, run.epoch = 2000, 1
    resumed = Progress.from_state(run.state_dict())
    assert resumed.catch_up(62, 3100, 40.0, owed=30) == 10
    assert (resumed.episodes, resumed.env_steps) == (60, 3000)
    resumed.observe_replay(104, 5200)  # the next epoch's episodes are all stored: 102 after the prefill
    assert not resumed.epoch_done(50)
    resumed.updates = 2000 + 30 + 400 - 1
    assert not resumed.epoch_done(50)
    resumed.updates += 1
    assert resumed.epoch_done(50)
    # A replay restarted without the run's log has fewer episodes: nothing to count, nothing held.
    fresh_replay = Progress.from_state(run.state_dict())
    assert fresh_replay.catch_up(3, 150, 40.0, owed=0) == 0 and fresh_replay.episodes == 50
