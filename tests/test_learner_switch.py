"""Unit tests of the switch and the reset (services/learner/switch.py): what each method does at
the switch, refusals, the feeder's phase before a warm-up; and the schedule and the first updates
across a switch, pinned as they were before the learner's split into parts."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from support.learner import make_td3, params_of, same, tiny_batch

from d2sr.core.config import LearnerConfig, SwitchSettings
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, SPARSE, method
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import TransportError
from d2sr.learner.feeder import RawBatch
from d2sr.learner.learner import train_step
from d2sr.learner.progress import Progress, ReplayQuality
from d2sr.learner.switch import AUTO_SWITCH_RETRY_S, Due, Schedule, SwitchResult, reset_networks, switch_to_sparse
from d2sr.learner.td3 import TD3, TD3Params
from d2sr.v1.replay_pb2 import ReplayStats


class FakeFeeder:
    def __init__(self) -> None:
        self.expected: list[tuple[int, int]] = []

    def expect(self, phase: int, min_phase_epoch: int) -> int:
        self.expected.append((phase, min_phase_epoch))
        return 3


class FakeReplay:
    def __init__(self, fail: bool = False) -> None:
        self.calls: list[tuple[int, bool]] = []
        self.fail = fail

    def set_phase(self, phase: int, recompute: bool) -> ReplayStats:
        self.calls.append((phase, recompute))
        if self.fail:
            raise TransportError("no answer on d2sr/x/replay/phase")
        return ReplayStats(phase=phase, phase_epoch=1)  # type: ignore[arg-type]


def switch(
    name: str, td3: TD3, progress: Progress, replay: FakeReplay, feeder: FakeFeeder, published: list[int]
) -> SwitchResult:
    return switch_to_sparse(
        method(name), progress, td3, feeder, replay.set_phase, lambda: published.append(progress.phase)
    )  # type: ignore[arg-type]


def test_d2sr_switch_resets_networks() -> None:
    # (That the normalisers survive is checked where it can fail: the broadcasts around the
    # reset, in test_learner_service.py.)
    td3 = make_td3()
    for _ in range(2):
        td3.update(tiny_batch(16))
    actor_before = params_of(td3.actor)
    progress, replay, feeder, published = Progress(phase=DENSE, updates=100), FakeReplay(), FakeFeeder(), []

    result = switch("d2sr", td3, progress, replay, feeder, published)

    assert result.ok and result.reset_done
    assert replay.calls == [(SPARSE, True)]  # recompute for D2SR; the replay keeps its buffer
    assert not same(actor_before, params_of(td3.actor)) and not td3.actor_opt.state
    assert feeder.expected == [(SPARSE, 1)]
    assert progress.switched and progress.phase == SPARSE and progress.resets == 1 and progress.switch_updates == 100
    assert published == [DENSE, SPARSE]  # the dense phase's last weights, then the reset's

    again = switch("d2sr", td3, progress, replay, feeder, published)
    assert not again.ok and "already switched" in again.message and not again.reset_done
    assert replay.calls == [(SPARSE, True)] and published == [DENSE, SPARSE] and progress.resets == 1


@pytest.mark.parametrize(
    ("name", "recompute", "resets"), [("d2s", False, False), ("d2s-recompute", True, False), ("d2s-reset", False, True)]
)
def test_each_switching_method_does_what_the_table_says(name: str, recompute: bool, resets: bool) -> None:
    td3 = make_td3()
    before = params_of(td3.critic1)
    progress, replay, feeder = Progress(phase=DENSE), FakeReplay(), FakeFeeder()
    result = switch(name, td3, progress, replay, feeder, [])
    assert result.ok and result.reset_done is resets
    assert replay.calls == [(SPARSE, recompute)]
    assert same(before, params_of(td3.critic1)) is not resets


@pytest.mark.parametrize("name", ["dense", "sparse"])
def test_methods_without_a_switch_refuse(name: str) -> None:
    td3 = make_td3()
    progress, replay = Progress(phase=method(name).initial_phase), FakeReplay()
    result = switch(name, td3, progress, replay, FakeFeeder(), [])
    assert not result.ok and "never switches" in result.message
    assert replay.calls == [] and not progress.switched


def test_the_feeder_takes_sparse_batches_before_the_warmup_is_asked_for() -> None:
    """The replay serves warm-up batches as soon as it grants them: by then the feeder must take
    sparse batches, or it drops them as of another phase and the warm-up comes out short."""
    progress, replay, feeder = Progress(phase=DENSE), FakeReplay(), FakeFeeder()
    expected_at_warmup: list[list[tuple[int, int]]] = []

    def warm_up() -> str:
        expected_at_warmup.append(list(feeder.expected))
        return ", warm-up of 5 updates"

    result = switch_to_sparse(method("d2sr"), progress, make_td3(), feeder, replay.set_phase, lambda: None, warm_up)  # type: ignore[arg-type]
    assert result.ok and result.message.endswith(", warm-up of 5 updates")
    assert expected_at_warmup == [[(SPARSE, 1)]] and feeder.expected == [(SPARSE, 1)]


def test_switch_without_replay_acknowledgement_changes_nothing() -> None:
    td3 = make_td3()
    before = params_of(td3.actor)
    progress, replay, feeder, published = Progress(phase=DENSE), FakeReplay(fail=True), FakeFeeder(), []
    result = switch("d2sr", td3, progress, replay, feeder, published)
    assert not result.ok and "did not acknowledge" in result.message
    assert same(before, params_of(td3.actor))
    assert not progress.switched and progress.phase == DENSE and feeder.expected == [] and published == []


# --- behaviour pinned across the learner's split into parts (issue 36) ------------------------

RECORDED_CURVE = Path(__file__).parent / "fixtures" / "curves" / "fetchpush-dense-r3-prefix.csv"
RECORDED_COUNTS = Path(__file__).parent / "fixtures" / "curves" / "push-120-prefix-s1-quality.csv"
SPARSE_TAIL = (
    [0.0] * 3 + [math.nan] + [0.0] * 2 + [0.1, 0.3, 0.2, 0.3, 0.25, 0.3, 0.3, 0.28, 0.5, 0.6, 0.6, 0.55] + [0.6] * 5
)
"""A made-up sparse phase: a floor (one epoch without a test result), a first rise, a second, flat."""
PINNED_LOSSES = [  # (critic_loss, actor_loss, mean_q, mean_target) per update
    (2.358788013458252, math.nan, -0.1751794070005417, -0.2131044715642929),
    (2.7087302207946777, 0.20352131128311157, -0.18904758989810944, -0.13124462962150574),
    (2.9349236488342285, math.nan, -0.16684432327747345, -0.0457325279712677),
    (1.95418381690979, math.nan, -0.160196453332901, -0.27197927236557007),  # the switch's reset before it
    (2.5891194343566895, 0.1617988646030426, -0.14843414723873138, -0.06833764910697937),
    (2.594973087310791, math.nan, -0.11929327249526978, -0.2378256618976593),  # a repeated reset before it
    (2.7027487754821777, 0.16984796524047852, -0.13621409237384796, -0.1890268176794052),
]
"""Computed by the learner as it was before the split (its `_update`, `do_switch` and repeated reset)."""


def recorded(path: Path, column: str) -> list[float]:
    with open(path, newline="") as f:
        return [float(row[column]) for row in csv.DictReader(f)]


def replay_batch(seed: int, n: int = 32) -> RawBatch:
    """A FetchReach-shaped batch as the feeder decodes it, half dense rows (R_d^3), half sparse."""
    rng = np.random.default_rng(seed)
    spec = env_spec("FetchReach-v4")
    obs, goal, act = spec.obs_dim, spec.goal_dim, spec.act_dim
    phases = np.array([DENSE, SPARSE] * (n // 2), np.uint8)
    f = np.float32
    return RawBatch(
        obs=rng.normal(size=(n, obs)).astype(f),
        action=rng.uniform(-1, 1, size=(n, act)).astype(f),
        reward=np.where(phases == DENSE, rng.uniform(0, 2, n), -1.0).astype(f),
        next_obs=rng.normal(size=(n, obs)).astype(f),
        goal=rng.normal(size=(n, goal)).astype(f),
        reward_phase=phases,
        phase=DENSE,
        phase_epoch=0,
        inserted_episodes=0,
        inserted_transitions=0,
    )


def test_the_first_updates_across_a_switch_and_a_reset_give_the_losses_pinned_before_the_split() -> None:
    """The learner's step (normalisers, per-row target clip, TD3) on fixed batches from a fixed
    seed, with the switch's reset after three updates and a repeated one after five: the same
    losses as before, so the RNG draws, the normaliser updates and the clip come in the same order."""
    cfg = LearnerConfig(env="FetchReach-v4", hidden_sizes=(16, 16), seed=3)
    spec = env_spec(cfg.env)
    torch.manual_seed(cfg.seed)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg))
    obs_norm = Normalizer(spec.obs_dim, cfg.norm_eps, cfg.norm_clip)
    goal_norm = Normalizer(spec.goal_dim, cfg.norm_eps, cfg.norm_clip)
    target_clip = TargetClip.of(cfg.switch.target_clip, cfg.rewards.dense_reward, cfg.gamma)
    progress = Progress(phase=DENSE)

    def steps(seeds: range) -> list[dict[str, float]]:
        return [train_step(replay_batch(i), td3, obs_norm, goal_norm, target_clip) for i in seeds]

    metrics = steps(range(3))
    assert switch_to_sparse(method("d2sr"), progress, td3, FakeFeeder(), FakeReplay().set_phase, lambda: None).ok  # type: ignore[arg-type]
    metrics += steps(range(3, 5))
    reset_networks(progress, td3)
    metrics += steps(range(5, 7))
    got = [(m["critic_loss"], m["actor_loss"], m["mean_q"], m["mean_target"]) for m in metrics]
    for update, (row, pinned) in enumerate(zip(got, PINNED_LOSSES, strict=True)):
        assert row == pytest.approx(pinned, rel=1e-5, abs=1e-7, nan_ok=True), update
    assert (progress.resets, progress.segment_start) == (2, 0)


class StandInNetworks:
    def reset(self) -> None:
        pass


def fired_by_schedule(
    settings: dict[str, object],
    success: list[float],
    distance: list[float] | None = None,
    dense_moved: list[float] | None = None,
) -> list[tuple[int, str, int, int]]:
    """Epoch by epoch as the learner ends them: what the schedule decides, carried out by the
    switch and the reset (on stand-ins for the networks, feeder and replay); for each epoch where
    something fired, (epoch, its `trigger` column, resets, segment start)."""
    cfg = LearnerConfig.flat(env="FetchPush-v4", **settings)
    run_method = method(cfg.rewards.method)
    schedule, progress = Schedule(cfg.switch, run_method), Progress(phase=run_method.initial_phase)
    fired = []
    for i, value in enumerate(success):
        progress.epoch += 1
        progress.success_history.append(value)
        progress.distance_history.append(distance[i] if distance else math.nan)
        if dense_moved is not None and not progress.switched:
            progress.quality = ReplayQuality({DENSE: int(dense_moved[i])}, {})
        due = schedule.at_epoch_end(progress, float(i))
        if due is not None and due.action == "switch":
            networks, feeder, replay = StandInNetworks(), FakeFeeder(), FakeReplay()
            assert switch_to_sparse(run_method, progress, networks, feeder, replay.set_phase, lambda: None).ok  # type: ignore[arg-type]
            progress.record(f"switch: {due.reason}")
        elif due is not None:
            reset_networks(progress, StandInNetworks())  # type: ignore[arg-type]
            progress.record(f"reset {progress.resets}: {due.reason}")
        if trigger := progress.take_trigger():
            fired.append((progress.epoch, trigger, progress.resets, progress.segment_start))
    return fired


def test_the_schedule_fires_on_recorded_sequences_as_the_learner_did_before_the_split() -> None:
    """The recorded FetchPush dense curve and seed 1's moved-object counts of push-120 under each
    trigger: the switch, the repeated resets (their window, their count, the segment each starts)
    and nothing for a method that never switches or a switch left to the operator. Recorded with
    the learner as it was before its switch and reset decisions moved into `Schedule`."""
    dense = recorded(RECORDED_CURVE, "test_success")
    distance = recorded(RECORDED_CURVE, "test_final_distance")
    gain = "(needs a gain of more than 0.02)"
    plateau = {"switch_trigger": "plateau", "switch_epoch": 0, "resets": 3}
    assert fired_by_schedule(
        {**plateau, "plateau_epochs": 4, "reset_plateau_epochs": 5, "min_switch_epoch": 8}, dense + SPARSE_TAIL
    ) == [
        (11, "switch: the dense phase plateaued: test success best 0.200 in the last 4 epochs vs 0.300 before "
         f"{gain}", 1, 11),
        (18, "reset 2: the sparse phase (reset 2 of at most 3) plateaued: test success best 0.100 in the last 5 "
         f"epochs vs 0.100 before {gain}", 2, 18),
        (24, "reset 3: the sparse phase (reset 3 of at most 3) plateaued: test success best 0.000 in the last 5 "
         f"epochs vs 0.100 before {gain}", 3, 24),
    ]  # fmt: skip
    assert fired_by_schedule(
        {**plateau, "method": "d2s", "plateau_epochs": 3, "min_switch_epoch": 2}, dense + SPARSE_TAIL
    ) == [
        (4, "switch: the dense phase plateaued: test success best 0.000 in the last 3 epochs vs 0.000 before "
         f"{gain}", 0, 4),
    ]  # fmt: skip
    by_distance = {"switch_epoch": 10, "plateau_indicator": "distance", "plateau_epochs": 3, "plateau_smooth": 2}
    assert fired_by_schedule({**by_distance, "resets": 2}, dense + dense, distance + distance) == [
        (10, "switch: switch epoch 10 reached", 1, 10),
        (17, "reset 2: the sparse phase (reset 2 of at most 2) plateaued: test distance (2-epoch mean) best 0.169 "
         f"in the last 3 epochs vs 0.186 before {gain}", 2, 17),
    ]  # fmt: skip
    samples = {"switch_trigger": "samples", "switch_samples": 150, "min_switch_epoch": 5, "switch_epoch": 40}
    samples.update(plateau_epochs=3, reset_plateau_epochs=5, resets=2)
    moved = recorded(RECORDED_COUNTS, "moved_episodes")
    assert fired_by_schedule(samples, [0.0] * 40, dense_moved=moved) == [
        (17, "switch: the dense phase stored 151 episodes that moved the object (--switch-samples 150)", 1, 17),
        (23, "reset 2: the sparse phase (reset 2 of at most 2) plateaued: test success best 0.000 in the last 5 "
         f"epochs vs 0.000 before {gain}", 2, 23),
    ]  # fmt: skip
    assert fired_by_schedule({**plateau, "method": "dense", "plateau_epochs": 3, "switch_epoch": 5}, dense) == []
    assert fired_by_schedule({"switch_trigger": "command", "plateau_epochs": 3, "resets": 3}, dense) == []


def test_a_switch_due_between_epoch_ends_is_tried_at_most_every_five_seconds() -> None:
    """A branch starts at its switch epoch, and a switch the replay does not acknowledge is tried
    again: between epoch ends at most every AUTO_SWITCH_RETRY_S, counted from the last try, an
    epoch end's included. The samples trigger is judged at epoch ends only."""
    schedule = Schedule(SwitchSettings(switch_epoch=3), method("d2sr"))
    progress = Progress(phase=DENSE, epoch=3)
    assert schedule.switch_retry(progress, 100.0) == "switch epoch 3 reached"
    assert schedule.switch_retry(progress, 100.0 + AUTO_SWITCH_RETRY_S - 0.1) is None
    assert schedule.switch_retry(progress, 100.0 + AUTO_SWITCH_RETRY_S) is not None
    assert schedule.at_epoch_end(progress, 200.0) == Due("switch", "switch epoch 3 reached")
    assert schedule.switch_retry(progress, 201.0) is None and schedule.switch_retry(progress, 205.0) is not None
    progress.switched = True
    assert schedule.switch_retry(progress, 300.0) is None and schedule.at_epoch_end(progress, 300.0) is None

    cfg = SwitchSettings(switch_trigger="samples", switch_samples=10, switch_epoch=0)
    samples = Schedule(cfg, method("d2sr"))
    progress = Progress(phase=DENSE, epoch=4, quality=ReplayQuality({DENSE: 12, SPARSE: 30}, {}))
    assert samples.switch_retry(progress, 0.0) is None  # no epoch has ended in this session yet
    due = samples.at_epoch_end(progress, 1.0)
    assert due is not None and due.action == "switch" and "stored 12 episodes" in due.reason  # the dense phase's
