"""TD3 (Fujimoto et al. 2018) as the D2SR paper uses it, readable top to bottom.

    a~  = clip(pi'(s') + clip(N(0, target_noise), -c, c), -1, 1)        target policy smoothing
    y   = clip(r + gamma * min(Q1'(s', a~), Q2'(s', a~)), lo, hi)       [lo, hi] per row: d2sr.core.target_clip
    L_Q = mean((Q1(s, a) - y)^2) + mean((Q2(s, a) - y)^2)               twin critics
    L_pi = -mean(Q1(s, pi(s))) + action_l2 * mean(pi(s)^2)              every `policy_delay` critic updates
    theta' <- polyak * theta' + (1 - polyak) * theta                    with the actor update

Observations and goals reach these functions already normalised (the learner's numpy
normalisers); goals are part of the state (HER), and Fetch episodes end only by time limit,
so there is no terminal mask. Each row carries its own [lo, hi] (by default the return range
of the reward that produced its r, which differs between rows after a D2S switch); an
infinite bound means no clip on that side.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from d2sr.core.networks import Actor, Critic
from d2sr.core.normalizer import Normalizer

if TYPE_CHECKING:
    from d2sr.core.config import LearnerConfig


@dataclass(frozen=True)
class TD3Params:
    """The TD3 hyper-parameters. Their defaults and docs are the learner's settings of the
    same names (LearnerConfig, the paper's values): build them with `TD3Params.of(cfg)`."""

    gamma: float
    polyak: float
    actor_lr: float
    critic_lr: float
    policy_delay: int
    target_noise: float
    target_noise_clip: float
    action_l2: float

    @classmethod
    def of(cls, cfg: LearnerConfig) -> TD3Params:
        """The TD3 settings of `cfg`, each read by its name."""
        return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})


@dataclass
class Batch:
    """One training batch as torch tensors on the learner's device; obs and goal normalised."""

    obs: torch.Tensor  # [B, obs_dim]
    goal: torch.Tensor  # [B, goal_dim]
    action: torch.Tensor  # [B, act_dim]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, obs_dim]
    target_low: torch.Tensor  # [B] lower bound of each row's TD target (-inf: none)
    target_high: torch.Tensor  # [B] upper bound (+inf: none)


FIELDS = ("obs", "goal", "action", "reward", "next_obs", "target_low", "target_high")
"""Batch's fields, in the order a staged batch lays them out."""


class BatchStager:
    """Builds each update's Batch on `device` from the replay's numpy arrays: obs, goal and
    next_obs normalised (numpy, no gradient through the normaliser), the other fields as given.

    On the CPU nothing is pinned and nothing copied that need not be: each field becomes a tensor
    over its float32 array (`torch.from_numpy`), so a batch may share memory with the arrays
    passed in; a read-only array (the wire's) or another dtype is copied once.

    On CUDA the fields are written, one numpy copy each, into one of two persistent pinned host
    buffers (the slots alternate), and the whole buffer goes to the device in one non-blocking
    copy into fresh device memory, which the Batch's fields are views of. The copy is queued on
    the device's current stream, so it runs after the kernels of the update before it, not beside
    them; what overlaps is the host's work on this batch (decoding, normalising, filling the other
    slot) with the device's on the last one, since the update waits for nothing on the device. A
    slot is refilled only once its last copy is done (a CUDA event; normally long since, else
    the host waits: it is then two batches ahead of the device)."""

    SLOTS = 2

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self._host: list[torch.Tensor | None] = [None] * self.SLOTS
        """Each slot's pinned float32 buffer, grown to the largest batch seen (CUDA only)."""
        self._copied: list[torch.cuda.Event | None] = [None] * self.SLOTS
        """Each slot's event recorded after its last copy was queued."""
        self._next = 0

    def __call__(
        self,
        obs: np.ndarray,
        goal: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        target_low: np.ndarray,
        target_high: np.ndarray,
        obs_norm: Normalizer,
        goal_norm: Normalizer,
    ) -> Batch:
        arrays = (obs_norm(obs), goal_norm(goal), action, reward, obs_norm(next_obs), target_low, target_high)
        if not self.cuda:
            return Batch(**{name: _host_tensor(a) for name, a in zip(FIELDS, arrays, strict=True)})
        return self._to_device(arrays)

    def _to_device(self, arrays: Sequence[np.ndarray]) -> Batch:
        sizes = [a.size for a in arrays]
        total = sum(sizes)
        slot = self._next
        self._next = (slot + 1) % self.SLOTS
        copied = self._copied[slot]
        if copied is not None and not copied.query():
            copied.synchronize()  # the slot's last copy has not run yet: do not overwrite it
        host = self._host[slot]
        if host is None or host.numel() < total:
            host = self._host[slot] = torch.empty(total, dtype=torch.float32, pin_memory=True)
        flat = host.numpy()
        offset = 0
        for a, n in zip(arrays, sizes, strict=True):
            np.copyto(flat[offset : offset + n].reshape(a.shape), a)
            offset += n
        on_device = host[:total].to(self.device, non_blocking=True)
        event = torch.cuda.Event()
        event.record(torch.cuda.current_stream(self.device))
        self._copied[slot] = event
        fields, offset = {}, 0
        for name, a, n in zip(FIELDS, arrays, sizes, strict=True):
            fields[name] = on_device[offset : offset + n].view(a.shape)
            offset += n
        return Batch(**fields)


def _host_tensor(a: np.ndarray) -> torch.Tensor:
    """`a` as a float32 CPU tensor: over its memory where torch can take it as it is, else copied once."""
    if a.dtype == np.float32 and a.flags.c_contiguous and a.flags.writeable:
        return torch.from_numpy(a)
    return torch.from_numpy(np.array(a, dtype=np.float32))  # torch refuses to share a read-only array


def make_batch(
    obs: np.ndarray,
    goal: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    next_obs: np.ndarray,
    target_low: np.ndarray,
    target_high: np.ndarray,
    obs_norm: Normalizer,
    goal_norm: Normalizer,
    device: torch.device | str = "cpu",
) -> Batch:
    """One batch on `device` by a `BatchStager` of its own: the same tensors as the learner's
    stager makes, for tests and tools that stage a batch now and then. The learner keeps one
    stager for the run (on CUDA its pinned buffers are made once, not per batch)."""
    stage = BatchStager(device)
    return stage(obs, goal, action, reward, next_obs, target_low, target_high, obs_norm, goal_norm)


# --- the maths -------------------------------------------------------------------------


def smoothed_target_action(
    target_actor: nn.Module, next_obs: torch.Tensor, goal: torch.Tensor, noise_std: float, noise_clip: float
) -> torch.Tensor:
    """pi'(s') plus Gaussian noise clipped to +-noise_clip, the sum clipped to the action range."""
    action = target_actor(next_obs, goal)
    noise = (torch.randn_like(action) * noise_std).clamp(-noise_clip, noise_clip)
    return (action + noise).clamp(-1.0, 1.0)


def td_target(
    reward: torch.Tensor,
    q1_next: torch.Tensor,
    q2_next: torch.Tensor,
    gamma: float,
    low: torch.Tensor,
    high: torch.Tensor,
) -> torch.Tensor:
    """r + gamma * min(Q1', Q2'), each row clipped to its own [low, high] (infinite: no clip)."""
    y = reward + gamma * torch.minimum(q1_next, q2_next)
    return torch.clamp(y, min=low, max=high)


def critic_loss(
    batch: Batch,
    critic1: nn.Module,
    critic2: nn.Module,
    target_actor: nn.Module,
    target_critic1: nn.Module,
    target_critic2: nn.Module,
    params: TD3Params,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Twin-critic TD loss against the smoothed, clipped target, and the batch's mean Q1 and
    mean target (0-d tensors on the device: not read here)."""
    with torch.no_grad():
        next_action = smoothed_target_action(
            target_actor, batch.next_obs, batch.goal, params.target_noise, params.target_noise_clip
        )
        y = td_target(
            batch.reward,
            target_critic1(batch.next_obs, batch.goal, next_action),
            target_critic2(batch.next_obs, batch.goal, next_action),
            params.gamma,
            batch.target_low,
            batch.target_high,
        )
    q1 = critic1(batch.obs, batch.goal, batch.action)
    q2 = critic2(batch.obs, batch.goal, batch.action)
    loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
    return loss, {"mean_q": q1.detach().mean(), "mean_target": y.mean()}


def actor_loss(batch: Batch, actor: nn.Module, critic1: nn.Module, action_l2: float) -> torch.Tensor:
    """-Q1(s, pi(s)) plus the action L2 penalty that keeps pre-tanh actions from saturating."""
    action = actor(batch.obs, batch.goal)
    return -critic1(batch.obs, batch.goal, action).mean() + action_l2 * action.pow(2).mean()


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, polyak: float) -> None:
    """target <- polyak * target + (1 - polyak) * online, every parameter in one foreach call
    (fewer kernel launches: measured 10 % less CPU per B=256 update with the fused Adam below)."""
    targets, onlines = list(target.parameters()), list(online.parameters())
    if len(targets) != len(onlines):
        raise ValueError(f"target has {len(targets)} parameters, online {len(onlines)}")
    torch._foreach_mul_(targets, polyak)
    torch._foreach_add_(targets, onlines, alpha=1.0 - polyak)


# --- the agent -------------------------------------------------------------------------


class TD3:
    """Actor, twin critics, their targets and two Adam optimizers, with the update and the reset."""

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int],
        params: TD3Params,
        device: torch.device | str = "cpu",
    ) -> None:
        self.dims = (obs_dim, goal_dim, act_dim)
        self.hidden_sizes = tuple(hidden_sizes)
        self.params = params
        self.device = torch.device(device)
        self.updates = 0
        """Critic updates since the last reset (drives the policy delay)."""
        self.reset()

    def reset(self) -> None:
        """Fresh random actor and critics (torch's default init, from the torch RNG), targets
        copied from them, optimizers recreated with empty state. Normalisers live outside."""
        self.actor = Actor(*self.dims, self.hidden_sizes).to(self.device)
        self.critic1 = Critic(*self.dims, self.hidden_sizes).to(self.device)
        self.critic2 = Critic(*self.dims, self.hidden_sizes).to(self.device)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic1 = copy.deepcopy(self.critic1).requires_grad_(False)
        self.target_critic2 = copy.deepcopy(self.critic2).requires_grad_(False)
        # Fused Adam: one kernel per step instead of a few per parameter (tests/bench/test_bench_update.py).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.params.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(
            [*self.critic1.parameters(), *self.critic2.parameters()], lr=self.params.critic_lr, fused=True
        )
        self.updates = 0

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One critic step; every `policy_delay`-th also an actor step and the target updates.

        Its statistics (critic_loss, mean_q, mean_target, and actor_loss: NaN without an actor
        step) are 0-d tensors on the device. Nothing here reads one: a read waits for the device
        to finish the update, so the learner sums them there and reads an epoch's sums once
        (`EpochStats`)."""
        loss_q, info = critic_loss(
            batch,
            self.critic1,
            self.critic2,
            self.target_actor,
            self.target_critic1,
            self.target_critic2,
            self.params,
        )
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        self.updates += 1
        metrics = {"critic_loss": loss_q.detach(), **info}
        if self.updates % self.params.policy_delay == 0:
            # The critics do not move during the actor step; only the actor's grads are used.
            loss_pi = actor_loss(batch, self.actor, self.critic1, self.params.action_l2)
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            polyak_update(self.target_actor, self.actor, self.params.polyak)
            polyak_update(self.target_critic1, self.critic1, self.params.polyak)
            polyak_update(self.target_critic2, self.critic2, self.params.polyak)
            metrics["actor_loss"] = loss_pi.detach()
        else:
            metrics["actor_loss"] = torch.full((), math.nan, device=self.device)
        return metrics

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic1": self.critic1.state_dict(),
            "critic2": self.critic2.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "target_critic1": self.target_critic1.state_dict(),
            "target_critic2": self.target_critic2.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic1", "critic2", "target_actor", "target_critic1", "target_critic2"):
            getattr(self, name).load_state_dict(state[name])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])  # (older checkpoints also hold a "return_range": unused)
