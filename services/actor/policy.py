"""The acting policy of a worker: the learner's actor network on normalised inputs, with the
paper's exploration (docs/design.md §4), built from the newest accepted `PolicyWeights`.

Weights are checked in full before they replace the ones in use; a rejection carries a short
reason (a counter key) and a message, and never changes the policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from d2sr.core import codec
from d2sr.core.config import ActorConfig
from d2sr.core.envs import EnvSpec
from d2sr.core.networks import Actor, actor_from_proto
from d2sr.core.normalizer import FrozenNormalizer
from d2sr.v1.learner_pb2 import PolicyWeights
from d2sr.v1.tensor_pb2 import RewardPhase

MAX_WEIGHTS_BYTES = 256 * 1024 * 1024
"""Larger weight payloads are rejected unread (the paper's 3 x 256 actor is about 0.6 MB)."""


class WeightsError(ValueError):
    """Weights that must not be used. `reason` is a short counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Exploration:
    """Exploration of training episodes: Gaussian noise of std `action_noise` (in units of the
    action range [-1, 1]) then clipping, and with probability `random_eps` a uniformly random
    action instead (HER's scheme)."""

    action_noise: float
    random_eps: float

    @classmethod
    def of(cls, cfg: ActorConfig) -> Exploration:
        """The exploration an actor's settings describe (ActorConfig is their one home)."""
        return cls(cfg.action_noise, cfg.random_eps)


@dataclass(frozen=True)
class LoadedWeights:
    """An accepted policy: network, normalisers and the facts episodes carry."""

    version: int
    phase: int
    actor: Actor
    obs_norm: FrozenNormalizer
    goal_norm: FrozenNormalizer


def actor_parameter_count(spec: EnvSpec, hidden_sizes: Sequence[int]) -> int:
    """Weights and biases of the actor MLP with these widths (Python ints: no overflow)."""
    widths = [spec.obs_dim + spec.goal_dim, *(int(w) for w in hidden_sizes), spec.act_dim]
    return sum(a * b + b for a, b in zip(widths, widths[1:], strict=False))


def load_weights(payload: bytes, *, run: str, spec: EnvSpec, current_version: int) -> LoadedWeights:
    """Parse and check a PolicyWeights payload; WeightsError naming the reason otherwise.

    Refused: unparsable or oversized payloads, weights of another run or env, versions not
    strictly newer than `current_version`, and any tensor of the wrong shape or with NaN/inf.
    """
    try:
        weights = codec.parse(PolicyWeights, payload, max_bytes=MAX_WEIGHTS_BYTES)
    except codec.CodecError as err:
        raise WeightsError(err.reason, str(err)) from None
    if weights.run != run:
        raise WeightsError("other_run", f"weights of run {weights.run!r}, this run is {run!r}")
    if weights.env_id != spec.env_id:
        raise WeightsError("other_env", f"weights for env {weights.env_id!r}, this env is {spec.env_id!r}")
    if weights.version <= current_version:
        raise WeightsError("stale_version", f"version {weights.version} is not newer than {current_version}")
    if weights.phase not in RewardPhase.values():
        raise WeightsError("bad_phase", f"unknown reward phase {weights.phase}")
    # The network is allocated from hidden_sizes before its tensors are checked: a few bytes
    # asking for huge layers must not allocate gigabytes. Every parameter travels as float32,
    # so an honest payload is larger than 4 bytes per parameter.
    params = actor_parameter_count(spec, weights.hidden_sizes)
    if params * 4 > len(payload):
        raise WeightsError(
            "bad_shape",
            f"version {weights.version}: hidden_sizes {list(weights.hidden_sizes)[:8]} need {params} parameters, "
            f"more than a payload of {len(payload)} bytes holds",
        )
    try:
        actor = actor_from_proto(weights, spec.obs_dim, spec.goal_dim, spec.act_dim)
        obs_norm = FrozenNormalizer.from_proto(
            weights.observation_normalizer, spec.obs_dim, "PolicyWeights.observation_normalizer"
        )
        goal_norm = FrozenNormalizer.from_proto(weights.goal_normalizer, spec.goal_dim, "PolicyWeights.goal_normalizer")
    except codec.CodecError as err:
        raise WeightsError(err.reason, f"version {weights.version}: {err}") from None
    actor.eval()
    for param in actor.parameters():
        param.requires_grad_(False)
    return LoadedWeights(weights.version, weights.phase, actor, obs_norm, goal_norm)


def explore(action: np.ndarray, exploration: Exploration, rng: np.random.Generator) -> np.ndarray:
    """The training action for a policy output `action` in [-1, 1]: noise, clip, and with
    probability random_eps a uniform random action instead."""
    noisy = action + exploration.action_noise * rng.standard_normal(action.shape)
    noisy = np.clip(noisy, -1.0, 1.0)
    if rng.random() < exploration.random_eps:
        noisy = rng.uniform(-1.0, 1.0, action.shape)
    return noisy.astype(np.float32)


class Policy:
    """What a worker acts with. Not thread-safe: a worker calls it from its own loop only."""

    def __init__(self, spec: EnvSpec, run: str, exploration: Exploration, rng: np.random.Generator) -> None:
        self.spec = spec
        self.run = run
        self.exploration = exploration
        self.rng = rng
        self.weights: LoadedWeights | None = None
        self.staged: LoadedWeights | None = None

    @property
    def version(self) -> int:
        """Version of the weights in use; 0 before any."""
        return 0 if self.weights is None else self.weights.version

    @property
    def newest_version(self) -> int:
        """Version of the newest accepted weights, staged or in use."""
        return self.staged.version if self.staged is not None else self.version

    @property
    def phase(self) -> int:
        """Reward phase of the weights in use; UNSPECIFIED before any."""
        return RewardPhase.REWARD_PHASE_UNSPECIFIED if self.weights is None else self.weights.phase

    def offer(self, payload: bytes) -> LoadedWeights:
        """Stage the weights in `payload` if they pass every check (WeightsError otherwise;
        nothing changes then). Staged weights are used from the next `commit`, so that one
        episode is collected with one version."""
        loaded = load_weights(payload, run=self.run, spec=self.spec, current_version=self.newest_version)
        self.staged = loaded
        return loaded

    def commit(self) -> LoadedWeights | None:
        """Start using the staged weights, if any; returns them."""
        loaded, self.staged = self.staged, None
        if loaded is not None:
            self.weights = loaded
        return loaded

    def mean_action(self, observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The network's action pi(obs_norm(obs), goal_norm(goal)); requires weights."""
        assert self.weights is not None
        w = self.weights
        with torch.no_grad():
            obs = torch.from_numpy(w.obs_norm(np.asarray(observation, np.float32)))
            g = torch.from_numpy(w.goal_norm(np.asarray(goal, np.float32)))
            return w.actor(obs, g).numpy().astype(np.float32)

    def act(self, observation: np.ndarray, goal: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        """Action in [-1, 1]^act_dim. Before any weights: uniformly random (also when
        deterministic, as there is no policy yet)."""
        if self.weights is None:
            return self.rng.uniform(-1.0, 1.0, self.spec.act_dim).astype(np.float32)
        action = self.mean_action(observation, goal)
        if deterministic:
            return action
        return explore(action, self.exploration, self.rng)
