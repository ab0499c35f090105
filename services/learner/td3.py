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
    """Normalise raw numpy inputs (no gradient flows through the normaliser) and move them to
    `device`. On CUDA each array goes through pinned host memory with a non-blocking copy, so the
    transfer overlaps the previous update's kernels."""
    cuda = torch.device(device).type == "cuda"

    def t(x: np.ndarray) -> torch.Tensor:
        host = torch.from_numpy(np.array(x, dtype=np.float32))
        return host.pin_memory().to(device, non_blocking=True) if cuda else host

    return Batch(
        obs=t(obs_norm(obs)),
        goal=t(goal_norm(goal)),
        action=t(action),
        reward=t(reward),
        next_obs=t(obs_norm(next_obs)),
        target_low=t(target_low),
        target_high=t(target_high),
    )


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
) -> tuple[torch.Tensor, dict[str, float]]:
    """Twin-critic TD loss against the smoothed, clipped target."""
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
    return loss, {"mean_q": float(q1.detach().mean()), "mean_target": float(y.mean())}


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

    def update(self, batch: Batch) -> dict[str, float]:
        """One critic step; every `policy_delay`-th also an actor step and the target updates."""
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
        metrics = {"critic_loss": float(loss_q.detach()), **info, "actor_loss": float("nan")}
        if self.updates % self.params.policy_delay == 0:
            # The critics do not move during the actor step; only the actor's grads are used.
            loss_pi = actor_loss(batch, self.actor, self.critic1, self.params.action_l2)
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            polyak_update(self.target_actor, self.actor, self.params.polyak)
            polyak_update(self.target_critic1, self.critic1, self.params.polyak)
            polyak_update(self.target_critic2, self.critic2, self.params.polyak)
            metrics["actor_loss"] = float(loss_pi.detach())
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
