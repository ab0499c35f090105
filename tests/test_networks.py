"""The actor's weights on the wire (issue 37, item 8): `actor_to_proto` copies the actor's tensors
to the host in one transfer, not one per tensor, and writes the same bytes as before."""

from __future__ import annotations

import pytest
import torch

from d2sr.core import codec
from d2sr.core.networks import Actor, actor_from_proto, actor_to_proto
from d2sr.v1.learner_pb2 import PolicyWeights


def per_tensor_proto(actor: Actor) -> PolicyWeights:
    """The weights as `actor_to_proto` wrote them before: each tensor copied to the host on its own."""
    weights = PolicyWeights(run="r", version=3)
    weights.hidden_sizes.extend(actor.hidden_sizes)
    for name, tensor in actor.state_dict().items():
        codec.encode(tensor.detach().to("cpu", torch.float32).numpy(), weights.actor.add(name=name).tensor)
    return weights


def trained_actor(hidden_sizes: tuple[int, ...]) -> Actor:
    torch.manual_seed(4)
    actor = Actor(10, 3, 4, hidden_sizes)
    with torch.no_grad():
        for p in actor.parameters():  # not just torch's init: values of every size and sign
            p.add_(torch.randn_like(p) * 3.0)
    return actor


@pytest.mark.parametrize("hidden_sizes", [(256, 256, 256), (32,), (7, 5)])
def test_the_weights_are_the_bytes_the_per_tensor_copies_wrote(hidden_sizes: tuple[int, ...]) -> None:
    actor = trained_actor(hidden_sizes)
    weights = PolicyWeights(run="r", version=3)
    weights.actor.add(name="left over")  # what was there before is replaced
    weights.hidden_sizes.append(9)
    actor_to_proto(actor, weights)
    assert weights.SerializeToString() == per_tensor_proto(actor).SerializeToString()
    back = actor_from_proto(weights, 10, 3, 4).state_dict()
    assert all(torch.equal(back[name], t) for name, t in actor.state_dict().items())


def test_the_actor_leaves_its_device_in_one_copy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Counted by the calls that copy a tensor to the host (`.cpu()`, `.to(cpu)`): it made one per
    tensor, each a blocking copy that waits for a GPU."""
    copies: list[str] = []
    to, cpu = torch.Tensor.to, torch.Tensor.cpu

    def counted_to(self: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        device = torch._C._nn._parse_to(*args, **kwargs)[0]
        if device is not None and device.type == "cpu":
            copies.append("to(cpu)")
        return to(self, *args, **kwargs)

    def counted_cpu(self: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        copies.append("cpu()")
        return cpu(self, *args, **kwargs)

    actor = trained_actor((256, 256, 256))
    tensors = len(actor.state_dict())
    monkeypatch.setattr(torch.Tensor, "to", counted_to)
    monkeypatch.setattr(torch.Tensor, "cpu", counted_cpu)
    actor_to_proto(actor, PolicyWeights())
    assert (tensors, copies) == (8, ["cpu()"])
