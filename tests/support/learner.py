"""Small TD3 agents and batches for the learner's unit tests (FetchReach-free shapes: 5
observation, 3 goal, 2 action values), and comparisons of network parameters."""

from __future__ import annotations

import torch
from torch import nn

from d2sr.core.config import LearnerConfig
from d2sr.learner.td3 import TD3, Batch, TD3Params

OBS, GOAL, ACT = 5, 3, 2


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


def params_of(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
