"""Unit tests of the learner's maths and bookkeeping: TD3 (smoothing, target clip per reward,
policy delay, polyak, losses), the reset, the switch and its schedule, batch decoding, counters,
the warm-up ledger, checkpoints."""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from support import random_batch, time_update
from torch import nn

from d2sr.core import atomic_file, codec
from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, SPARSE, method
from d2sr.core.normalizer import Normalizer
from d2sr.core.rewards import reward
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import TransportError
from d2sr.learner import checkpoint, startup
from d2sr.learner.evaluation import aggregate, split_episodes
from d2sr.learner.feeder import RawBatch, decode_batch
from d2sr.learner.learner import train_step
from d2sr.learner.progress import Progress, ReplayQuality
from d2sr.learner.reporting import EpochStats
from d2sr.learner.startup import RefusalError, check_checkpoint
from d2sr.learner.switch import AUTO_SWITCH_RETRY_S, Due, Schedule, SwitchResult, reset_networks, switch_to_sparse
from d2sr.learner.td3 import (
    TD3,
    Batch,
    BatchStager,
    TD3Params,
    actor_loss,
    critic_loss,
    make_batch,
    polyak_update,
    smoothed_target_action,
    td_target,
)
from d2sr.learner.warmup import WarmupLedger, Warmups
from d2sr.v1.learner_pb2 import EvalResult
from d2sr.v1.replay_pb2 import PhaseQuality, ReplayStats, SampleBatch

GAMMA = 0.98
OBS, GOAL, ACT = 5, 3, 2


class ConstActor(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0], ACT), self.value)


class ConstCritic(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0],), self.value)


def tiny_batch(n: int = 4, reward_value: float = -1.0, bounds: tuple[float, float] = (-50.0, 0.0)) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(
        obs=torch.randn(n, OBS, generator=g),
        goal=torch.randn(n, GOAL, generator=g),
        action=torch.rand(n, ACT, generator=g) * 2 - 1,
        reward=torch.full((n,), reward_value),
        next_obs=torch.randn(n, OBS, generator=g),
        target_low=torch.full((n,), bounds[0]),
        target_high=torch.full((n,), bounds[1]),
    )


def make_td3(**settings: float) -> TD3:
    torch.manual_seed(0)
    return TD3(OBS, GOAL, ACT, (16, 16), TD3Params.of(LearnerConfig(**settings)))  # type: ignore[arg-type]


# --- target policy smoothing ---------------------------------------------------------------


def test_smoothing_noise_is_clipped_at_target_noise_clip() -> None:
    torch.manual_seed(1)
    obs, goal = torch.zeros(4000, OBS), torch.zeros(4000, GOAL)
    action = smoothed_target_action(ConstActor(0.0), obs, goal, noise_std=10.0, noise_clip=0.5)
    assert action.abs().max().item() == pytest.approx(0.5)
    # With std 10 nearly every draw hits the clip, on both sides.
    assert (action.abs() == 0.5).float().mean() > 0.9 and (action == -0.5).any() and (action == 0.5).any()


def test_smoothed_action_is_clipped_to_the_action_range() -> None:
    torch.manual_seed(2)
    obs, goal = torch.zeros(2000, OBS), torch.zeros(2000, GOAL)
    action = smoothed_target_action(ConstActor(0.9), obs, goal, noise_std=0.2, noise_clip=0.5)
    assert action.max().item() == 1.0  # 0.9 + noise reaches past 1 and is clipped
    assert action.min().item() >= 0.4 - 1e-6


def test_smoothing_noise_has_the_configured_std_below_the_clip() -> None:
    torch.manual_seed(3)
    obs, goal = torch.zeros(20000, OBS), torch.zeros(20000, GOAL)
    action = smoothed_target_action(ConstActor(0.0), obs, goal, noise_std=0.2, noise_clip=0.5)
    assert action.std().item() == pytest.approx(0.2, rel=0.05)


# --- TD target and its clip per reward -------------------------------------------------------


def y(r: float, q1: float, q2: float, rng: tuple[float, float]) -> float:
    low, high = torch.tensor([rng[0]]), torch.tensor([rng[1]])
    return td_target(torch.tensor([r]), torch.tensor([q1]), torch.tensor([q2]), GAMMA, low, high).item()


def test_td_target_takes_the_min_of_the_twin_targets() -> None:
    no_clip = (-math.inf, math.inf)
    assert y(-1.0, -10.0, -20.0, no_clip) == pytest.approx(-1.0 + GAMMA * -20.0)
    assert y(0.5, 3.0, 2.0, no_clip) == pytest.approx(0.5 + GAMMA * 2.0)


def test_sparse_target_is_clipped_to_minus_one_over_one_minus_gamma_and_zero() -> None:
    rng = reward("sparse").return_range(GAMMA)
    assert rng == pytest.approx((-1.0 / (1 - GAMMA), 0.0)) and rng[0] == pytest.approx(-50.0)
    assert y(-1.0, -100.0, -100.0, rng) == pytest.approx(-50.0)  # -99 -> -50
    assert y(0.0, 10.0, 10.0, rng) == 0.0  # 9.8 -> 0
    assert y(-1.0, -20.0, -20.0, rng) == pytest.approx(-1.0 - GAMMA * 20.0)  # inside: untouched


def test_r3_target_is_clipped_to_zero_and_two_over_one_minus_gamma() -> None:
    rng = reward("r3").return_range(GAMMA)
    assert rng == pytest.approx((0.0, 2.0 / (1 - GAMMA)))
    assert y(2.0, 200.0, 300.0, rng) == pytest.approx(100.0)
    assert y(0.0, -5.0, -5.0, rng) == 0.0
    assert y(1.0, 50.0, 60.0, rng) == pytest.approx(1.0 + GAMMA * 50.0)


def test_unbounded_side_of_r1_is_not_clipped() -> None:
    rng = reward("r1").return_range(GAMMA)
    assert rng[0] == -math.inf and rng[1] == 0.0
    assert y(-1.0, -1000.0, -1000.0, rng) == pytest.approx(-1.0 - GAMMA * 1000.0)
    assert y(0.0, 5.0, 5.0, rng) == 0.0


def mixed_d2s_batch(mode: str) -> tuple[Batch, np.ndarray]:
    """After a D2S switch: rows of old episodes keep R_d^3 (1.9 here), new ones are sparse (-1)."""
    phases = np.array([DENSE, SPARSE, DENSE, SPARSE, DENSE, SPARSE], np.uint8)
    low, high = TargetClip.of(mode, "r3", GAMMA).bounds(phases)
    rewards = np.where(phases == DENSE, 1.9, -1.0).astype(np.float32)
    n = len(phases)
    zeros = np.zeros((n, OBS), np.float32)
    batch = make_batch(
        zeros, np.zeros((n, GOAL), np.float32), np.zeros((n, ACT), np.float32), rewards, zeros, low, high,
        Normalizer(OBS), Normalizer(GOAL),
    )  # fmt: skip
    return batch, phases


def d2s_targets(mode: str, q_next: float) -> tuple[np.ndarray, np.ndarray]:
    batch, phases = mixed_d2s_batch(mode)
    q = torch.full((len(phases),), q_next)
    return td_target(batch.reward, q, q, GAMMA, batch.target_low, batch.target_high).numpy(), phases


def test_d2s_targets_are_clipped_per_row_to_the_reward_that_produced_them() -> None:
    # Critics that learned the dense return (~90): dense rows keep a positive target, sparse rows <= 0.
    y_rows, phases = d2s_targets("reward", 90.0)
    assert (y_rows[phases == DENSE] > 0).all()
    assert y_rows[phases == DENSE] == pytest.approx(1.9 + GAMMA * 90.0)
    assert (y_rows[phases == SPARSE] <= 0).all() and y_rows[phases == SPARSE] == pytest.approx(0.0)
    # Far below: sparse rows are held at -1/(1-gamma), dense rows at 0 (R_d^3 >= 0).
    y_rows, phases = d2s_targets("reward", -500.0)
    assert y_rows[phases == SPARSE] == pytest.approx(-50.0) and y_rows[phases == DENSE] == pytest.approx(0.0)


def test_target_clip_sparse_cuts_every_row_at_zero_and_none_clips_nothing() -> None:
    y_rows, _ = d2s_targets("sparse", 90.0)  # the authors' code: dense targets cut at 0 too
    assert y_rows == pytest.approx(np.zeros(len(y_rows)))
    y_rows, phases = d2s_targets("none", 90.0)
    assert y_rows[phases == SPARSE] == pytest.approx(-1.0 + GAMMA * 90.0)
    with pytest.raises(ValueError, match="unknown target clip"):
        TargetClip.of("tight", "r3", GAMMA)


def test_critic_loss_by_hand() -> None:
    # Q1 = 1, Q2 = 3 online; targets 2 and 4 -> y = r + gamma * 2 = -1 + 1.96 = 0.96, clipped to 0 (sparse).
    params = TD3Params.of(LearnerConfig(gamma=GAMMA))
    nets = (ConstCritic(1.0), ConstCritic(3.0), ConstActor(0.0), ConstCritic(2.0), ConstCritic(4.0))
    loss, info = critic_loss(tiny_batch(reward_value=-1.0), *nets, params)
    assert loss.item() == pytest.approx((1.0 - 0.0) ** 2 + (3.0 - 0.0) ** 2)
    assert info["mean_q"] == pytest.approx(1.0) and info["mean_target"] == 0.0
    loss, _ = critic_loss(tiny_batch(reward_value=-1.0, bounds=(-math.inf, math.inf)), *nets, params)
    assert loss.item() == pytest.approx((1.0 - 0.96) ** 2 + (3.0 - 0.96) ** 2)


def test_actor_loss_by_hand() -> None:
    class LinearQ(nn.Module):  # Q(s, g, a) = sum(a)
        def forward(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            return action.sum(-1)

    batch = tiny_batch()
    # pi = 0.5 everywhere: -Q = -(0.5 * ACT) = -1; L2 = action_l2 * 0.25.
    assert actor_loss(batch, ConstActor(0.5), LinearQ(), action_l2=1.0).item() == pytest.approx(-1.0 + 0.25)
    assert actor_loss(batch, ConstActor(0.5), LinearQ(), action_l2=0.0).item() == pytest.approx(-1.0)


# --- polyak and the policy delay ---------------------------------------------------------------


def test_polyak_update_is_exact() -> None:
    target, online = nn.Linear(2, 2), nn.Linear(2, 2)
    nn.init.constant_(target.weight, 1.0), nn.init.constant_(target.bias, -2.0)
    nn.init.constant_(online.weight, 3.0), nn.init.constant_(online.bias, 2.0)
    polyak_update(target, online, 0.95)
    assert torch.allclose(target.weight, torch.full((2, 2), 0.95 * 1.0 + 0.05 * 3.0))
    assert torch.allclose(target.bias, torch.full((2,), 0.95 * -2.0 + 0.05 * 2.0))
    assert torch.equal(online.weight, torch.full((2, 2), 3.0))  # the online net is untouched


def params_of(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_actor_and_targets_change_only_every_second_update() -> None:
    td3 = make_td3(policy_delay=2, polyak=0.5)
    batch = tiny_batch(16)
    names = ("actor", "critic1", "critic2", "target_actor", "target_critic1", "target_critic2")
    for step in range(1, 7):
        before = {n: params_of(getattr(td3, n)) for n in names}
        metrics = td3.update(batch)
        after = {n: params_of(getattr(td3, n)) for n in names}
        assert not same(before["critic1"], after["critic1"]) and not same(before["critic2"], after["critic2"])
        delayed = step % 2 == 0
        for n in ("actor", "target_actor", "target_critic1", "target_critic2"):
            assert same(before[n], after[n]) is not delayed, (step, n)
        assert math.isnan(metrics["actor_loss"]) is not delayed


def test_targets_follow_by_polyak_after_the_delayed_step() -> None:
    td3 = make_td3(policy_delay=1, polyak=0.9)
    target_before = params_of(td3.target_critic1)
    td3.update(tiny_batch(8))
    online_after = params_of(td3.critic1)
    for t0, o, t in zip(target_before, online_after, td3.target_critic1.parameters(), strict=True):
        assert torch.allclose(t, 0.9 * t0 + 0.1 * o, atol=1e-7)


def test_td3_learns_a_constant_reward_within_the_clip() -> None:
    # r = -1 forever: Q -> -1/(1-gamma) = -50 with gamma 0.98; the clip keeps it within [-50, 0].
    td3 = make_td3(gamma=0.5, critic_lr=1e-2)
    batch = tiny_batch(32, reward_value=-1.0)
    for _ in range(400):
        metrics = td3.update(batch)
    assert metrics["mean_q"] == pytest.approx(-2.0, abs=0.2)  # -1 / (1 - 0.5)


# --- the reset ---------------------------------------------------------------------------------


def test_reset_reinitialises_every_network_and_empties_the_optimizers() -> None:
    td3 = make_td3()
    for _ in range(4):
        td3.update(tiny_batch(16))
    assert td3.actor_opt.state and td3.critic_opt.state
    names = ("actor", "critic1", "critic2", "target_actor", "target_critic1", "target_critic2")
    before = {n: params_of(getattr(td3, n)) for n in names}
    td3.reset()
    for n in names:
        for old, new in zip(before[n], params_of(getattr(td3, n)), strict=True):
            assert not torch.equal(old, new), n
    assert not td3.actor_opt.state and not td3.critic_opt.state
    assert td3.updates == 0
    # Targets start as copies of the fresh online nets, and the optimizers drive the fresh nets.
    assert same(params_of(td3.actor), params_of(td3.target_actor))
    assert same(params_of(td3.critic1), params_of(td3.target_critic1))
    assert same(params_of(td3.critic2), params_of(td3.target_critic2))
    opt_params = {id(p) for group in td3.critic_opt.param_groups for p in group["params"]}
    assert opt_params == {id(p) for p in [*td3.critic1.parameters(), *td3.critic2.parameters()]}
    assert {id(p) for p in td3.actor_opt.param_groups[0]["params"]} == {id(p) for p in td3.actor.parameters()}


def test_reset_draws_from_the_torch_rng() -> None:
    a, b = make_td3(), make_td3()
    torch.manual_seed(7)
    a.reset()
    torch.manual_seed(7)
    b.reset()
    assert same(params_of(a.actor), params_of(b.actor)) and same(params_of(a.critic2), params_of(b.critic2))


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
    target_clip = TargetClip.of(cfg.target_clip, cfg.dense_reward, cfg.gamma)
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
    cfg = LearnerConfig(env="FetchPush-v4", **settings)  # type: ignore[arg-type]
    run_method = method(cfg.method)
    schedule, progress = Schedule(cfg, run_method), Progress(phase=run_method.initial_phase)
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
        if trigger := progress.take_fired():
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
    schedule = Schedule(LearnerConfig(env="FetchReach-v4", switch_epoch=3), method("d2sr"))
    progress = Progress(phase=DENSE, epoch=3)
    assert schedule.switch_retry(progress, 100.0) == "switch epoch 3 reached"
    assert schedule.switch_retry(progress, 100.0 + AUTO_SWITCH_RETRY_S - 0.1) is None
    assert schedule.switch_retry(progress, 100.0 + AUTO_SWITCH_RETRY_S) is not None
    assert schedule.at_epoch_end(progress, 200.0) == Due("switch", "switch epoch 3 reached")
    assert schedule.switch_retry(progress, 201.0) is None and schedule.switch_retry(progress, 205.0) is not None
    progress.switched = True
    assert schedule.switch_retry(progress, 300.0) is None and schedule.at_epoch_end(progress, 300.0) is None

    cfg = LearnerConfig(env="FetchPush-v4", switch_trigger="samples", switch_samples=10, switch_epoch=0)
    samples = Schedule(cfg, method("d2sr"))
    progress = Progress(phase=DENSE, epoch=4, quality=ReplayQuality({DENSE: 12, SPARSE: 30}, {}))
    assert samples.switch_retry(progress, 0.0) is None  # no epoch has ended in this session yet
    due = samples.at_epoch_end(progress, 1.0)
    assert due is not None and due.action == "switch" and "stored 12 episodes" in due.reason  # the dense phase's


# --- batches, normalisation, counters, evaluation, checkpoints ----------------------------------


def sample_batch(b: int, obs_dim: int = 10, goal_dim: int = 3, act_dim: int = 4) -> SampleBatch:
    rng = np.random.default_rng(0)
    msg = SampleBatch(phase=DENSE, phase_epoch=2, inserted_episodes=7, inserted_transitions=350)  # type: ignore[arg-type]
    codec.encode(rng.normal(size=(b, obs_dim)).astype(np.float32), msg.observation)
    codec.encode(rng.normal(size=(b, act_dim)).astype(np.float32), msg.action)
    codec.encode(rng.normal(size=(b,)).astype(np.float32), msg.reward)
    codec.encode(rng.normal(size=(b, obs_dim)).astype(np.float32), msg.next_observation)
    codec.encode(rng.normal(size=(b, goal_dim)).astype(np.float32), msg.goal)
    codec.encode(rng.normal(size=(b, goal_dim)).astype(np.float32), msg.next_achieved_goal)
    codec.encode(np.zeros(b, bool), msg.relabeled)
    return msg


def test_decode_batch_checks_shapes_strictly() -> None:
    spec = env_spec("FetchReach-v4")
    raw = decode_batch(sample_batch(8).SerializeToString(), spec, 8)
    assert raw.obs.shape == (8, 10) and raw.goal.shape == (8, 3) and raw.reward.shape == (8,)
    assert (raw.phase, raw.phase_epoch, raw.inserted_episodes, raw.inserted_transitions) == (DENSE, 2, 7, 350)
    with pytest.raises(codec.CodecError):
        decode_batch(sample_batch(8).SerializeToString(), spec, 16)  # wrong batch size
    with pytest.raises(codec.CodecError):
        decode_batch(sample_batch(8, obs_dim=25).SerializeToString(), spec, 8)  # FetchPush shapes
    bad = sample_batch(8)
    codec.encode(np.full(8, np.nan, np.float32), bad.reward)
    with pytest.raises(codec.CodecError):
        decode_batch(bad.SerializeToString(), spec, 8)
    with pytest.raises(codec.CodecError):
        decode_batch(b"\xff\xff\xff", spec, 8)


def test_decode_batch_reads_each_rows_reward_phase() -> None:
    spec = env_spec("FetchReach-v4")
    assert (decode_batch(sample_batch(4).SerializeToString(), spec, 4).reward_phase == DENSE).all()  # absent
    msg = sample_batch(4)
    codec.encode(np.array([DENSE, SPARSE, SPARSE, DENSE], np.uint8), msg.reward_phase)
    assert decode_batch(msg.SerializeToString(), spec, 4).reward_phase.tolist() == [DENSE, SPARSE, SPARSE, DENSE]
    codec.encode(np.array([DENSE, 7, SPARSE, DENSE], np.uint8), msg.reward_phase)
    with pytest.raises(codec.CodecError, match="reward_phase"):
        decode_batch(msg.SerializeToString(), spec, 4)
    codec.encode(np.array([DENSE, SPARSE], np.uint8), msg.reward_phase)
    with pytest.raises(codec.CodecError, match="reward_phase"):
        decode_batch(msg.SerializeToString(), spec, 4)


def test_make_batch_normalises_and_clips_without_grad() -> None:
    norm_o, norm_g = Normalizer(OBS, clip=5.0), Normalizer(GOAL, clip=5.0)
    raw = random_batch(64, OBS, GOAL, ACT, np.random.default_rng(0))
    norm_o.update(raw["obs"])
    norm_g.update(raw["goal"])
    raw["obs"][0] = 1e6
    batch = make_batch(**raw, obs_norm=norm_o, goal_norm=norm_g)
    assert batch.obs.dtype == torch.float32 and not batch.obs.requires_grad
    assert batch.obs.abs().max().item() == pytest.approx(5.0)
    assert torch.allclose(batch.reward, torch.from_numpy(raw["reward"]))


def test_the_cpu_stager_pins_nothing_and_copies_only_what_torch_cannot_share(monkeypatch: pytest.MonkeyPatch) -> None:
    """On the CPU a batch's tensors are the float32 arrays themselves (`torch.from_numpy`): no
    pinned memory and no copy of a field that is already a writable float32 array; a read-only
    one (as decoded from the wire) is copied once, without torch's warning about it."""

    def no_pinning(*args: object, **kwargs: object) -> None:
        raise AssertionError("pinned memory on the CPU")

    monkeypatch.setattr(torch.Tensor, "pin_memory", no_pinning)
    raw = random_batch(32, OBS, GOAL, ACT, np.random.default_rng(1))
    batch = BatchStager("cpu")(**raw, obs_norm=Normalizer(OBS), goal_norm=Normalizer(GOAL))
    for name in ("action", "reward", "target_low", "target_high"):
        assert np.shares_memory(getattr(batch, name).numpy(), raw[name]), name
    wire = {name: np.frombuffer(a.tobytes(), np.float32).reshape(a.shape) for name, a in raw.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns on a tensor over a read-only array
        from_wire = BatchStager("cpu")(**wire, obs_norm=Normalizer(OBS), goal_norm=Normalizer(GOAL))
    assert not np.shares_memory(from_wire.action.numpy(), wire["action"])
    assert torch.equal(from_wire.action, batch.action) and torch.equal(from_wire.obs, batch.obs)


class FakeEvent:
    """torch.cuda.Event as the stager uses it; `done` says whether the copies before it have run."""

    made: list[FakeEvent] = []

    def __init__(self) -> None:
        self.done = True
        self.waited = 0
        FakeEvent.made.append(self)

    def record(self, stream: object = None) -> None:
        pass

    def query(self) -> bool:
        return self.done

    def synchronize(self) -> None:
        self.waited += 1
        self.done = True


def test_the_cuda_stager_copies_each_batch_once_through_two_pinned_slots(monkeypatch: pytest.MonkeyPatch) -> None:
    """The CUDA path with the device faked (pinned memory is plain memory, the host-to-device copy
    a clone): two pinned buffers made once and used in turn, one non-blocking copy a batch, the
    fields views of it, and a slot refilled only after its last copy has run."""
    pinned: list[torch.Tensor] = []
    copies: list[bool] = []
    empty, to = torch.empty, torch.Tensor.to

    def fake_empty(*size: int, pin_memory: bool = False, **kwargs: object) -> torch.Tensor:
        t = empty(*size, **kwargs)  # type: ignore[arg-type]
        if pin_memory:
            pinned.append(t)
        return t

    def fake_to(self: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        device = torch._C._nn._parse_to(*args, **kwargs)[0]
        if device is not None and device.type == "cuda":
            assert any(self.untyped_storage().data_ptr() == p.untyped_storage().data_ptr() for p in pinned)
            copies.append(bool(kwargs.get("non_blocking")))
            return self.clone()
        return to(self, *args, **kwargs)

    FakeEvent.made = []
    monkeypatch.setattr(torch, "empty", fake_empty)
    monkeypatch.setattr(torch.Tensor, "to", fake_to)
    monkeypatch.setattr(torch.cuda, "Event", FakeEvent)
    monkeypatch.setattr(torch.cuda, "current_stream", lambda device=None: None)
    obs_norm, goal_norm = Normalizer(OBS), Normalizer(GOAL)
    raws = [random_batch(16, OBS, GOAL, ACT, np.random.default_rng(i)) for i in range(4)]
    obs_norm.update(raws[0]["obs"])
    stager = BatchStager("cuda:1")
    batches = [stager(**raws[0], obs_norm=obs_norm, goal_norm=goal_norm)]
    FakeEvent.made[0].done = False  # the first batch's copy is still queued on the device
    batches += [stager(**raw, obs_norm=obs_norm, goal_norm=goal_norm) for raw in raws[1:]]
    assert len(pinned) == 2 and copies == [True] * 4  # one buffer a slot, one copy a batch
    assert FakeEvent.made[0].waited == 1 and all(e.waited == 0 for e in FakeEvent.made[1:])  # slot 0 again
    reference = BatchStager("cpu")
    for raw, batch in zip(raws, batches, strict=True):
        want = reference(**raw, obs_norm=obs_norm, goal_norm=goal_norm)
        storage = batch.obs.untyped_storage().data_ptr()
        for name in ("obs", "goal", "action", "reward", "next_obs", "target_low", "target_high"):
            got = getattr(batch, name)
            assert torch.equal(got, getattr(want, name)) and got.untyped_storage().data_ptr() == storage, name
    bigger = random_batch(32, OBS, GOAL, ACT, np.random.default_rng(9))  # a larger batch grows its slot
    assert torch.equal(
        stager(**bigger, obs_norm=obs_norm, goal_norm=goal_norm).reward, torch.from_numpy(bigger["reward"])
    )
    assert len(pinned) == 3


def host_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Every read of a tensor's value into Python or to the host from now on, by name (each would
    wait for a CUDA device to finish the work queued before it)."""
    reads: list[str] = []
    to = torch.Tensor.to

    def counted(name: str) -> object:
        original = getattr(torch.Tensor, name)

        def read(self: torch.Tensor, *args: object, **kwargs: object) -> object:
            reads.append(name)
            return original(self, *args, **kwargs)

        return read

    for name in ("item", "tolist", "numpy", "cpu", "__float__", "__int__", "__bool__", "__index__"):
        monkeypatch.setattr(torch.Tensor, name, counted(name))

    def to_host(self: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        device = torch._C._nn._parse_to(*args, **kwargs)[0]
        if device is not None and device.type == "cpu":
            reads.append("to(cpu)")
        return to(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", to_host)
    return reads


def test_an_update_reads_nothing_back_and_the_epoch_reads_its_sums_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """No host sync in an update (it read four floats, each a wait for a CUDA device) nor in adding
    its statistics to the epoch's; the epoch's summary reads them once, with the values the
    per-update floats gave: critic loss and mean Q over all updates, the actor loss over those
    with an actor step."""
    td3, batch = make_td3(policy_delay=2), tiny_batch(16)
    monkeypatch.setattr(EpochStats, "STACK_EVERY", 2)  # blocks of two updates, and one left over
    stats = EpochStats(wait_s=0.0, episodes=0)
    reads = host_reads(monkeypatch)
    metrics = []
    for _ in range(5):  # critic only, with the actor step, ...
        metrics.append(td3.update(batch))
        stats.add(metrics[-1])
    assert reads == []
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for m in metrics for v in m.values())
    summary = stats.summary(wait_s=0.0, episodes=10)
    assert reads == ["tolist"] and len(stats._blocks) == 2
    monkeypatch.undo()
    values = [{k: float(v) for k, v in m.items()} for m in metrics]
    actor = [v["actor_loss"] for v in values if not math.isnan(v["actor_loss"])]
    assert len(actor) == 2
    critic_sum = mean_q_sum = 0.0
    for v in values:  # summed as Python floats, as before
        critic_sum += v["critic_loss"]
        mean_q_sum += v["mean_q"]
    assert summary["critic_loss"] == critic_sum / 5 and summary["mean_q"] == mean_q_sum / 5
    assert summary["actor_loss"] == (actor[0] + actor[1]) / 2
    empty = EpochStats(wait_s=0.0, episodes=0).summary(wait_s=0.0, episodes=0)
    assert all(math.isnan(empty[k]) for k in ("critic_loss", "actor_loss", "mean_q", "updates_per_episode"))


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


def test_split_and_aggregate_eval() -> None:
    assert split_episodes(10, 3) == [4, 3, 3] and split_episodes(10, 1) == [10] and split_episodes(1, 2) == [1, 0]
    results = [
        EvalResult(episodes=3, success_rate=1.0, mean_final_distance=0.01),
        EvalResult(episodes=1, success_rate=0.0, mean_final_distance=0.2),
    ]
    success, distance, n = aggregate(results)
    assert success == pytest.approx(0.75) and distance == pytest.approx((0.03 + 0.2) / 4) and n == 4
    assert math.isnan(aggregate([])[0])


def test_td3_state_dict_roundtrip_and_atomic_checkpoint(tmp_path: Path) -> None:
    td3 = make_td3()
    for _ in range(3):
        td3.update(tiny_batch(8))
    path = checkpoint.path_in(tmp_path)
    checkpoint.save(path, {"td3": td3.state_dict(), "rng": checkpoint.rng_state("cpu")})
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary file left
    other = make_td3()
    other.reset()
    state = checkpoint.load(path)
    other.load_state_dict(state["td3"])
    assert same(params_of(td3.actor), params_of(other.actor))
    assert same(params_of(td3.target_critic2), params_of(other.target_critic2))
    assert (
        other.updates == 3
        and other.critic_opt.state_dict()["state"].keys() == td3.critic_opt.state_dict()["state"].keys()
    )
    # The RNG states come back: the same draws follow.
    checkpoint.set_rng_state(state["rng"], "cpu")
    first = torch.rand(3)
    checkpoint.set_rng_state(state["rng"], "cpu")
    assert torch.equal(first, torch.rand(3))


def test_a_checkpoint_write_cut_short_leaves_a_file_the_next_learner_removes(tmp_path: Path) -> None:
    path = checkpoint.path_in(tmp_path)
    checkpoint.save(path, {"rng": checkpoint.rng_state("cpu")})
    killed = atomic_file.temporary_path(path, 4194305)  # a learner killed between open and rename
    killed.write_bytes(b"half a checkpoint")
    mine = atomic_file.temporary_path(path)  # this process's own write in progress
    mine.write_bytes(b"")
    others = [tmp_path / "episodes.mcap", atomic_file.temporary_path(tmp_path / "branch.json", 4194305)]
    for other in others:
        other.write_bytes(b"x")
    assert checkpoint.remove_leftovers(tmp_path) == [killed]
    assert not killed.exists() and mine.exists() and all(p.exists() for p in others)
    assert checkpoint.load(path)["rng"]  # the checkpoint itself untouched
    assert checkpoint.remove_leftovers(tmp_path) == []


def test_missing_or_foreign_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.load(checkpoint.path_in(tmp_path))
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="cannot read"):
        checkpoint.load(checkpoint.path_in(tmp_path))


def test_time_update_measures_one_update() -> None:  # the benchmarks' yardstick
    seconds = time_update(64, env_id="FetchReach-v4", hidden_sizes=(32, 32), repeats=3, warmup=1)
    assert math.isfinite(seconds) and seconds > 0.0


def test_a_checkpoint_of_another_method_env_or_shape_is_refused(tmp_path: Path) -> None:
    saved = {"config": to_dict(LearnerConfig(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64)))}
    check_checkpoint(LearnerConfig(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64)), saved, tmp_path)
    for other in (
        LearnerConfig(env="FetchPush-v4", method="d2sr", hidden_sizes=(64, 64)),
        LearnerConfig(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)),
        LearnerConfig(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64, 64)),
    ):
        with pytest.raises(RefusalError, match="checkpoint"):
            check_checkpoint(other, saved, tmp_path)
    # A branch may change the method, but only from a prefix still in its dense phase.
    prefix = {**saved, "progress": {"phase": DENSE, "switched": False}}
    check_checkpoint(
        LearnerConfig(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)), prefix, tmp_path, branch=True
    )
    for cfg, state, why in (
        (
            LearnerConfig(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)),
            {**prefix, "progress": {"phase": SPARSE, "switched": True}},
            "switched already",
        ),
        (LearnerConfig(env="FetchReach-v4", method="sparse", hidden_sizes=(64, 64)), prefix, "does not start"),
        (
            LearnerConfig(env="FetchReach-v4", method="d2s", dense_reward="r2", hidden_sizes=(64, 64)),
            prefix,
            "dense_reward",
        ),
    ):
        with pytest.raises(RefusalError, match=why):
            check_checkpoint(cfg, state, tmp_path, branch=True)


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


def test_a_resumed_runs_old_metrics_csv_gets_todays_header_and_keeps_its_rows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from d2sr.learner.reporting import CSV_FIELDS, upgrade_header

    path = tmp_path / "metrics.csv"
    old = ["epoch", "env_steps", "test_success", "retired_column"]  # an older schema, and a dropped column
    path.write_text(",".join(old) + "\n1,2500,0.1,x\n2,5000,0.2,y\n")
    upgrade_header(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames or ()) == CSV_FIELDS
    assert [(r["epoch"], r["env_steps"], r["test_success"]) for r in rows] == [
        ("1", "2500", "0.1"),
        ("2", "5000", "0.2"),
    ]
    assert all(r["moved_episodes"] == "" for r in rows)  # what the old schema lacked stays empty
    assert "retired_column" in caplog.text and list(tmp_path.iterdir()) == [path]  # no temporary left
    before = path.read_text()
    upgrade_header(path)  # today's header: left as it is
    assert path.read_text() == before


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


TODAYS_PROGRESS = {
    "phase": SPARSE, "epoch": 12, "updates": 4800, "episodes": 130, "prefill_episodes": 2, "env_steps": 6500,
    "weights_version": 250, "switched": True, "resets": 1, "switch_updates": 3900, "wall_time_s": 321.5,
    "last_test_success": 0.4, "success_history": [0.0, 0.1], "distance_history": [0.2, 0.1], "segment_start": 10,
    "warmup_updates": 700, "warmup_owed": 300, "warmup_grant": 1, "warmup_lost": 2, "fired": "",
    "moved_at_epoch": 0, "reached_at_epoch": 14,
}  # fmt: skip
"""`Progress.state_dict()` as the learner wrote it before the warm-up ledger had a state of its own."""


def test_a_checkpoint_from_before_the_ledger_resumes_with_its_warmup_debt(tmp_path: Path) -> None:
    """A run checkpointed in the middle of a warm-up by the learner of before the split resumes
    with the rest owed, its grant's number and its losses, and every other counter as it was."""
    cfg = LearnerConfig(env="FetchReach-v4", hidden_sizes=(16, 16), out_dir=tmp_path)
    spec = env_spec(cfg.env)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg))
    state = {
        "td3": td3.state_dict(),
        "obs_norm": Normalizer(spec.obs_dim).state_dict(),
        "goal_norm": Normalizer(spec.goal_dim).state_dict(),
        "progress": dict(TODAYS_PROGRESS),
        "rng": checkpoint.rng_state("cpu"),
    }
    progress, ledger, *_ = startup.build(cfg, spec, method("d2sr"), ReplayStats(), state)
    assert ledger == WarmupLedger(updates=700, owed=300, grant=1, lost=2)
    kept = {k: v for k, v in TODAYS_PROGRESS.items() if not k.startswith("warmup_")}
    assert progress.state_dict() == kept
    # Written again, it keeps its ledger apart; a checkpoint from before grants were numbered has none.
    assert WarmupLedger.from_checkpoint({"progress": progress.state_dict(), "warmup": ledger.state_dict()}) == ledger
    older = {k: v for k, v in TODAYS_PROGRESS.items() if k not in ("warmup_grant", "warmup_lost")}
    assert WarmupLedger.from_checkpoint({"progress": older}) == WarmupLedger(updates=700, owed=300)
    assert Progress.from_state(older).state_dict() == kept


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
