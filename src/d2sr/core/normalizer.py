"""Running mean/std normaliser of observations and goals (eps 0.01, clip 5, as HER).

The learner updates it from training data and broadcasts its state with the weights; actor
workers apply the broadcast state. It is kept across the D2SR network reset.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from d2sr.core import codec
from d2sr.v1.learner_pb2 import NormalizerState


class Normalizer:
    def __init__(self, dim: int, eps: float = 0.01, clip: float = 5.0) -> None:
        self.dim = dim
        self.eps = eps
        self.clip = clip
        self.sum = np.zeros(dim, np.float64)
        self.sumsq = np.zeros(dim, np.float64)
        self.count = 0
        self.mean = np.zeros(dim, np.float32)
        self.std = np.ones(dim, np.float32)

    def update(self, x: np.ndarray) -> None:
        """Add the rows of `x` ([N, dim]) to the running statistics."""
        x = np.asarray(x, np.float64).reshape(-1, self.dim)
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += x.shape[0]
        mean = self.sum / self.count
        var = np.maximum(self.eps**2, self.sumsq / self.count - np.square(mean))
        self.mean = mean.astype(np.float32)
        self.std = np.sqrt(var).astype(np.float32)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32, copy=False)

    def state_dict(self) -> dict[str, Any]:
        return {
            "sum": self.sum.copy(),
            "sumsq": self.sumsq.copy(),
            "count": self.count,
            "eps": self.eps,
            "clip": self.clip,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.eps, self.clip = float(state["eps"]), float(state["clip"])
        self.sum = np.asarray(state["sum"], np.float64).copy()
        self.sumsq = np.asarray(state["sumsq"], np.float64).copy()
        self.count = int(state["count"])
        if self.count:
            self.update(np.zeros((0, self.dim)))
        else:
            self.mean, self.std = np.zeros(self.dim, np.float32), np.ones(self.dim, np.float32)

    def to_proto(self) -> NormalizerState:
        state = NormalizerState(count=self.count, clip=self.clip)
        codec.encode(self.mean, state.mean)
        codec.encode(self.std, state.std)
        return state


class FrozenNormalizer:
    """The normaliser an actor applies: mean/std from a NormalizerState, never updated."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, clip: float) -> None:
        self.mean, self.std, self.clip = mean, std, clip

    @classmethod
    def from_proto(cls, state: NormalizerState, dim: int, field: str) -> FrozenNormalizer:
        mean = codec.decode(state.mean, f"{field}.mean", dtype=np.float32, shape=(dim,), finite=True)
        std = codec.decode(state.std, f"{field}.std", dtype=np.float32, shape=(dim,), finite=True)
        if (std <= 0).any():
            raise codec.CodecError(f"{field}.std", "must be > 0", "bad_value")
        if not state.clip > 0:
            raise codec.CodecError(f"{field}.clip", f"must be > 0, got {state.clip}", "bad_value")
        return cls(mean, std, state.clip)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32, copy=False)
