"""Unit tests of the learner's maths (services/learner/td3.py): target policy smoothing, the TD
target and its clip per reward, the losses, polyak and the policy delay, the reset, batches
(normalisation and the CPU and CUDA stagers) and an update without host reads."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from support.data import random_batch
from support.learner import ACT, GOAL, OBS, make_td3, params_of, same, tiny_batch
from torch import nn

from d2sr.core.config import LearnerConfig
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.normalizer import Normalizer
from d2sr.core.rewards import reward
from d2sr.core.target_clip import TargetClip
from d2sr.learner.reporting import EpochStats
from d2sr.learner.td3 import (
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

GAMMA = 0.98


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


# --- batches: normalisation and staging, no host reads -----------------------------------------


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
