"""The actor and critic MLPs (3 x 256 ReLU in the paper). Actor workers and the learner
build the same Actor, so broadcast state dicts load without translation."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from d2sr.core import codec
from d2sr.v1.learner_pb2 import PolicyWeights


def mlp(in_dim: int, hidden_sizes: Sequence[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_sizes:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(normalised obs, normalised goal) -> action in [-1, 1]^act_dim."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.hidden_sizes = tuple(hidden_sizes)
        self.net = mlp(obs_dim + goal_dim, hidden_sizes, act_dim)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([obs, goal], dim=-1)))


class Critic(nn.Module):
    """Q(normalised obs, normalised goal, action) -> [B]."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, hidden_sizes: Sequence[int]) -> None:
        super().__init__()
        self.net = mlp(obs_dim + goal_dim + act_dim, hidden_sizes, 1)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, goal, action], dim=-1)).squeeze(-1)


def expected_shapes(in_dim: int, hidden_sizes: Sequence[int], out_dim: int) -> dict[str, tuple[int, ...]]:
    """The state-dict shapes of `mlp(in_dim, hidden_sizes, out_dim)` inside an Actor, in order."""
    shapes: dict[str, tuple[int, ...]] = {}
    widths = [in_dim, *hidden_sizes, out_dim]
    for layer, (n_in, n_out) in enumerate(zip(widths, widths[1:], strict=False)):
        index = 2 * layer  # Linear, ReLU, Linear, ReLU, ...
        shapes[f"net.{index}.weight"] = (n_out, n_in)
        shapes[f"net.{index}.bias"] = (n_out,)
    return shapes


def actor_to_proto(actor: Actor, weights: PolicyWeights) -> None:
    """Write the actor's architecture and state dict (float32, in order) into `weights`.

    The tensors leave the actor's device in one copy: flattened and joined there, copied to the
    host once (each blocking copy waits for the device), then split into views of that copy."""
    del weights.hidden_sizes[:]
    weights.hidden_sizes.extend(actor.hidden_sizes)
    del weights.actor[:]
    state = actor.state_dict()
    if not state:
        return
    on_host = torch.cat([t.detach().reshape(-1).to(torch.float32) for t in state.values()]).cpu()
    parts = torch.split(on_host, [t.numel() for t in state.values()])
    for (name, tensor), part in zip(state.items(), parts, strict=True):
        item = weights.actor.add(name=name)
        codec.encode(part.view(tensor.shape).numpy(), item.tensor)


def actor_from_proto(weights: PolicyWeights, obs_dim: int, goal_dim: int, act_dim: int) -> Actor:
    """An Actor with the broadcast parameters; CodecError naming the field on any mismatch."""
    if not weights.hidden_sizes or min(weights.hidden_sizes) <= 0 or max(weights.hidden_sizes) > 65536:
        raise codec.CodecError(
            "PolicyWeights.hidden_sizes", f"invalid widths {list(weights.hidden_sizes)}", "bad_shape"
        )
    got = {item.name: item for item in weights.actor}
    shapes = expected_shapes(obs_dim + goal_dim, list(weights.hidden_sizes), act_dim)
    if list(got) != list(shapes):
        raise codec.CodecError("PolicyWeights.actor", f"parameters {list(got)}, expected {list(shapes)}", "bad_shape")
    for name, shape in shapes.items():  # before allocating anything of the claimed size
        if tuple(got[name].tensor.shape) != shape:
            raise codec.CodecError(
                f"PolicyWeights.actor[{name}]",
                f"shape {list(got[name].tensor.shape)}, expected {list(shape)}",
                "bad_shape",
            )
    actor = Actor(obs_dim, goal_dim, act_dim, list(weights.hidden_sizes))
    expected = actor.state_dict()
    state = {
        name: torch.from_numpy(
            np.array(
                codec.decode(
                    got[name].tensor,
                    f"PolicyWeights.actor[{name}]",
                    dtype=np.float32,
                    shape=tuple(t.shape),
                    finite=True,
                )
            )
        )
        for name, t in expected.items()
    }
    actor.load_state_dict(state)
    return actor
