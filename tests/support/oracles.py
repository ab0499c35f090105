"""Oracles: what the code under test must give, written again from the contract (docs/design.md)
on purpose, independently of d2sr's code: the dense rewards, the replay's future-goal rule and
its verdict on an episode."""

from __future__ import annotations

import math

import numpy as np

from d2sr.core import codec
from d2sr.core.envs import env_spec
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.replay_pb2 import SampleBatch


def independent_reward(
    name: str, gripper: np.ndarray, achieved: np.ndarray, goal: np.ndarray, has_object: bool
) -> np.ndarray:
    """docs/design.md §1's table, written out again on purpose (not via d2sr.core.rewards)."""
    g = np.asarray(gripper, np.float64)
    a = np.asarray(achieved, np.float64)
    d = np.asarray(goal, np.float64)
    d2 = np.sqrt(((a - d) ** 2).sum(axis=-1))
    d1 = np.sqrt(((g - a) ** 2).sum(axis=-1)) if has_object else np.zeros_like(d2)
    if name == "r1":
        return -d2
    if name == "r2":
        return -d1 - d2
    if name == "r3":
        return (1 - np.tanh(d1)) + (1 - np.tanh(d2))
    if name == "r4":
        return 1 - d1 - d2
    if name == "sparse":
        return np.where(d2 > 0.05, -1.0, 0.0)
    raise AssertionError(name)


def decode_batch(batch: SampleBatch) -> dict[str, np.ndarray]:
    """Every field of a replay SampleBatch as an array."""
    names = (
        "observation",
        "action",
        "reward",
        "next_observation",
        "goal",
        "next_achieved_goal",
        "relabeled",
        "reward_phase",
    )
    return {n: codec.decode(getattr(batch, n), n) for n in names}


def check_her_batch(b: dict[str, np.ndarray], steps: int, k: int) -> None:
    """The future-goal rule on a batch drawn from coded episodes (see coded_arrays)."""
    rel = b["relabeled"]
    ep = b["observation"][:, 0]
    t = b["observation"][:, 1]
    assert np.array_equal(b["action"][:, 0], t)
    assert np.array_equal(b["next_observation"][:, 0], ep) and np.array_equal(b["next_observation"][:, 1], t + 1)
    assert np.array_equal(b["next_achieved_goal"][:, :2], np.stack([ep, t + 1], axis=1))
    goal = b["goal"]
    # Not relabelled: the episode's own desired goal at t.
    assert np.array_equal(goal[~rel], np.stack([ep, t, -np.ones_like(t)], axis=1)[~rel])
    # Relabelled: the achieved goal at t' in [t+1, T] of the same episode.
    assert np.all(goal[rel, 2] == 1) and np.array_equal(goal[rel, 0], ep[rel])
    assert np.all(goal[rel, 1] >= t[rel] + 1) and np.all(goal[rel, 1] <= steps)
    n = len(rel)
    p = 1 - 1 / (1 + k)
    sd = math.sqrt(n * p * (1 - p)) if 0 < p < 1 else 0
    assert abs(rel.sum() - n * p) <= 5 * sd + 1e-9


def episode_fields(env_id: str) -> dict[str, tuple[int, ...]]:
    """The shape of every tensor of an `env_id` Episode, from the contract (docs/design.md §7)."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    return {
        "observation": (t + 1, spec.obs_dim),
        "achieved_goal": (t + 1, spec.goal_dim),
        "desired_goal": (t, spec.goal_dim),
        "action": (t, spec.act_dim),
        "is_success": (t,),
    }


def oracle_episode(payload: bytes, key_actor: str, max_bytes: int, env_id: str = "FetchReach-v4") -> str | None:
    """The rejection reason a replay of `env_id` episodes must give, or None if the episode is
    valid. Written from the contract (docs/design.md §7, the replay README), independently of
    the replay's code."""
    fields = episode_fields(env_id)
    if len(payload) > max_bytes:
        return "oversized"
    try:
        ep = Episode.FromString(payload)
    except Exception:
        return "unparsable"
    if ep.actor_id != key_actor:
        return "actor_mismatch"
    if ep.env_id not in ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4"):
        return "unknown_env"
    if ep.env_id != env_id:
        return "wrong_env"
    for name, shape in fields.items():
        tensor = getattr(ep, name)
        if tensor.dtype not in range(1, 7):
            return "bad_dtype"
        if tensor.dtype != 1:
            return "bad_dtype"
        if any(d < 0 for d in tensor.shape):
            return "bad_shape"
        if tuple(tensor.shape) != shape:
            return "bad_shape"
        if len(tensor.data) != 4 * math.prod(shape):
            return "bad_size"
        if not np.isfinite(np.frombuffer(tensor.data, np.float32)).all():
            return "non_finite"
    success = np.frombuffer(ep.is_success.data, np.float32)
    if not np.isin(success, (0.0, 1.0)).all():
        return "bad_value"
    return None
