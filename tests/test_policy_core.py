"""Networks, their wire form, and the normaliser shared by learner and actors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from d2sr.core import codec
from d2sr.core.networks import Actor, Critic, actor_from_proto, actor_to_proto
from d2sr.core.normalizer import FrozenNormalizer, Normalizer
from d2sr.v1.learner_pb2 import PolicyWeights


def test_actor_and_critic_shapes() -> None:
    actor, critic = Actor(25, 3, 4, (64, 64, 64)), Critic(25, 3, 4, (64, 64, 64))
    obs, goal = torch.randn(8, 25), torch.randn(8, 3)
    action = actor(obs, goal)
    assert action.shape == (8, 4) and action.abs().max() <= 1.0
    assert critic(obs, goal, action).shape == (8,)
    assert sum(isinstance(m, torch.nn.ReLU) for m in actor.net) == 3


def test_actor_round_trips_through_policy_weights() -> None:
    torch.manual_seed(0)
    actor = Actor(10, 3, 4, (32, 16))
    weights = PolicyWeights(version=3)
    actor_to_proto(actor, weights)
    copy = actor_from_proto(PolicyWeights.FromString(weights.SerializeToString()), 10, 3, 4)
    obs, goal = torch.randn(5, 10), torch.randn(5, 3)
    torch.testing.assert_close(copy(obs, goal), actor(obs, goal))


def test_bad_weights_are_rejected_naming_the_field() -> None:
    weights = PolicyWeights()
    actor_to_proto(Actor(10, 3, 4, (32,)), weights)
    with pytest.raises(
        codec.CodecError, match=r"PolicyWeights.actor\[net.0.weight\]: shape \[32, 13\], expected \[32, 28\]"
    ):
        actor_from_proto(weights, 25, 3, 4)
    nan = PolicyWeights.FromString(weights.SerializeToString())
    codec.encode(np.full((32, 13), np.nan, np.float32), nan.actor[0].tensor)
    with pytest.raises(codec.CodecError, match="NaN or inf"):
        actor_from_proto(nan, 10, 3, 4)
    missing = PolicyWeights.FromString(weights.SerializeToString())
    del missing.actor[-1]
    with pytest.raises(codec.CodecError, match="parameters"):
        actor_from_proto(missing, 10, 3, 4)
    del missing.hidden_sizes[:]
    with pytest.raises(codec.CodecError, match="hidden_sizes"):
        actor_from_proto(missing, 10, 3, 4)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=5), st.floats(-5, 5), st.floats(0.001, 3))
def test_normalizer_matches_numpy(chunks: list[int], loc: float, scale: float) -> None:
    rng = np.random.default_rng(1)
    data = [rng.normal(loc, scale, (n, 3)) for n in chunks]
    norm = Normalizer(3, eps=0.01, clip=5.0)
    for chunk in data:
        norm.update(chunk)
    allx = np.concatenate(data)
    np.testing.assert_allclose(norm.mean, allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(norm.std, np.maximum(allx.std(0), 0.01), rtol=1e-3, atol=1e-4)
    out = norm(allx)
    assert out.dtype == np.float32 and np.abs(out).max() <= 5.0


def test_normalizer_state_and_frozen_copy() -> None:
    norm = Normalizer(2)
    norm.update(np.array([[0.0, 10.0], [2.0, 10.0]]))
    restored = Normalizer(2)
    restored.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(restored.mean, norm.mean)
    assert restored.std[1] == pytest.approx(0.01)  # constant input: std floored at eps
    frozen = FrozenNormalizer.from_proto(norm.to_proto(), 2, "obs")
    x = np.array([[1.0, 10.5]], np.float32)
    np.testing.assert_allclose(frozen(x), norm(x))
    assert frozen(np.array([[1.0, 1000.0]], np.float32))[0, 1] == 5.0
    with pytest.raises(codec.CodecError, match=r"obs.mean: shape \[2\], expected \[3\]"):
        FrozenNormalizer.from_proto(norm.to_proto(), 3, "obs")
