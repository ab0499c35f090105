"""Who acts in an evaluation: a run's policy (checkpoint.pt or policy.pt) as an actor worker
holds it, a file written by `d2sr export`, or a baseline (all-zero or random actions)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.python_logging import one_line
from d2sr.evaluation.config import BASELINES, EvaluateConfig, EvaluateError

if TYPE_CHECKING:
    from collections.abc import Callable

    from d2sr.actor.policy import Policy
    from d2sr.core.shipped_policy import ShippedPolicy


ACTION_STREAM = 0x72616E64
"""Mixed into each episode's seed ("rand" in ASCII) for the random policy's actions."""


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy loaded for evaluation (a run's, an exported file's or a baseline) with its env:
    what evaluation needs, the env and who acts in it."""

    spec: EnvSpec
    source: str
    """checkpoint, shipped, zero or random."""
    obs_noise: float
    policy: Policy | None = None
    """The worker's policy (None for zero and random)."""
    shipped: ShippedPolicy | None = None
    """The policy's contents, as policy.pt holds them (None for zero and random)."""
    exported: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    """An exported file's batched act (d2sr export), None otherwise."""
    exported_meta: dict[str, str] | None = None
    """Its metadata: env, method, progress."""
    run_dir: Path | None = None
    """The run the policy is of (its config.yaml names the run's seed; --ship writes into it)."""

    @property
    def method(self) -> str | None:
        if self.exported_meta is not None:
            return self.exported_meta.get("method")
        return self.shipped.method if self.shipped is not None else None

    @property
    def epoch(self) -> int | None:
        if self.exported_meta is not None:
            return int(self.exported_meta.get("epoch", 0))
        return self.shipped.epoch if self.shipped is not None else None

    @property
    def env_steps(self) -> int | None:
        if self.exported_meta is not None:
            return int(self.exported_meta.get("env_steps", 0))
        return self.shipped.env_steps if self.shipped is not None else None


def load_run(cfg: EvaluateConfig) -> LoadedPolicy:
    """Who acts: the run's policy (checkpoint.pt or policy.pt) as a worker would hold it, or a
    baseline; EvaluateError naming the problem."""
    source = cfg.source
    if source in BASELINES:
        assert cfg.env is not None  # validate() made sure
        return LoadedPolicy(ENVS[cfg.env], source, obs_noise=0.0)
    assert cfg.run_dir is not None
    if source == "exported":
        from d2sr.export.formats import runner

        try:
            act, meta = runner(cfg.run_dir)
        except ValueError as err:
            raise EvaluateError(str(err)) from None
        if cfg.env is not None and meta["env_id"] != cfg.env:
            raise EvaluateError(f"{cfg.run_dir}: the exported policy is of {meta['env_id']}, not --env {cfg.env}")
        return LoadedPolicy(
            ENVS[meta["env_id"]], source, float(meta.get("obs_noise", 0.0)), exported=act, exported_meta=meta
        )
    from d2sr.core.shipped_policy import ShippedPolicyError, read_policy  # torch: only to load

    try:
        file = cfg.policy_file()
        shipped = read_policy(file)
    except (ValueError, ShippedPolicyError) as err:
        raise EvaluateError(str(err)) from None
    if cfg.env is not None and shipped.env_id != cfg.env:
        raise EvaluateError(f"{file.path}: the {file.what} is of {shipped.env_id}, not --env {cfg.env}")
    policy = worker_policy(shipped, file.path, file.what, np.random.default_rng(cfg.seed))
    return LoadedPolicy(ENVS[shipped.env_id], file.kind, shipped.obs_noise, policy, shipped, run_dir=file.run_dir)


def worker_policy(shipped: ShippedPolicy, path: Path, what: str, rng: np.random.Generator) -> Policy:
    """The actor worker's Policy holding `shipped`, fed through the PolicyWeights message the
    learner broadcasts and checked as broadcast weights are (shapes, NaN/inf, phase)."""
    from d2sr.actor.policy import Exploration, Policy, WeightsError
    from d2sr.core import codec
    from d2sr.core.networks import Actor, actor_to_proto
    from d2sr.v1.learner_pb2 import NormalizerState, PolicyWeights

    spec = ENVS[shipped.env_id]
    try:
        actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, shipped.hidden_sizes)
        actor.load_state_dict(shipped.actor)
        weights = PolicyWeights(
            run=shipped.run, env_id=spec.env_id, version=max(1, shipped.weights_version), phase=shipped.phase
        )
        actor_to_proto(actor, weights)
        for field, stats in (
            (weights.observation_normalizer, shipped.obs_norm),
            (weights.goal_normalizer, shipped.goal_norm),
        ):
            field.CopyFrom(NormalizerState(count=stats.count, clip=stats.clip))
            codec.encode(stats.mean.numpy(), field.mean)
            codec.encode(stats.std.numpy(), field.std)
        policy = Policy(spec, weights.run, Exploration(0.0, 0.0), rng)
        policy.offer(weights.SerializeToString())
        policy.commit()
    except (KeyError, TypeError, ValueError, RuntimeError, WeightsError) as err:
        raise EvaluateError(f"{path}: corrupt {what} ({one_line(err)})") from None
    return policy


def actor_of(loaded: LoadedPolicy, episode_seed: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """`act(observation, goal)` for one episode: the policy's deterministic action, zeros, or
    uniform random actions from a generator seeded by the episode's seed."""
    act_dim = loaded.spec.act_dim
    if loaded.source == "zero":
        zeros = np.zeros(act_dim, np.float32)
        return lambda obs, goal: zeros
    if loaded.source == "random":
        rng = np.random.default_rng(np.random.SeedSequence([episode_seed, ACTION_STREAM]))
        return lambda obs, goal: rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
    if loaded.exported is not None:
        exported = loaded.exported
        return lambda obs, goal: exported(obs[None], goal[None])[0]
    policy = loaded.policy
    assert policy is not None
    return lambda obs, goal: policy.act(obs, goal, deterministic=True)
