"""Data the tests build: episodes (random, plausible, coded, pushed), raw TD3 batches, a
hand-built FetchReach expert and its weights, normaliser states and a trained run without
training (`fake_run`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from d2sr.core import codec
from d2sr.core.envs import ENVS, env_spec
from d2sr.core.methods import DENSE
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import NormalizerState, PolicyWeights

if TYPE_CHECKING:
    from d2sr.core.networks import Actor

# -- episodes and batches ------------------------------------------------------------------


def random_episode(rng: np.random.Generator, env_id: str, actor_id: str, index: int, phase: int = 1) -> Episode:
    """A valid Episode of `env_id` shapes with random content (is_success all 0)."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    ep = Episode(env_id=env_id, actor_id=actor_id, episode_index=index, phase=phase)  # type: ignore[arg-type]
    codec.encode(rng.normal(size=(t + 1, spec.obs_dim)).astype(np.float32), ep.observation)
    codec.encode(rng.normal(size=(t + 1, spec.goal_dim)).astype(np.float32), ep.achieved_goal)
    codec.encode(rng.normal(size=(t, spec.goal_dim)).astype(np.float32), ep.desired_goal)
    codec.encode(rng.uniform(-1, 1, size=(t, spec.act_dim)).astype(np.float32), ep.action)
    codec.encode(np.zeros(t, np.float32), ep.is_success)
    return ep


def random_batch(
    batch_size: int, obs_dim: int, goal_dim: int, act_dim: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """A synthetic raw TD3 batch of the right shapes, sparse rewards and the sparse target clip."""
    from d2sr.core.methods import SPARSE
    from d2sr.core.target_clip import TargetClip

    f = np.float32
    low, high = TargetClip.of("reward", "r3", 0.98).bounds(np.full(batch_size, SPARSE))
    return {
        "obs": rng.normal(size=(batch_size, obs_dim)).astype(f),
        "goal": rng.normal(size=(batch_size, goal_dim)).astype(f),
        "action": rng.uniform(-1, 1, size=(batch_size, act_dim)).astype(f),
        "reward": -rng.integers(0, 2, size=batch_size).astype(f),
        "next_obs": rng.normal(size=(batch_size, obs_dim)).astype(f),
        "target_low": low,
        "target_high": high,
    }


def random_arrays(rng: np.random.Generator, env_id: str = "FetchPush-v4", marker: float = 0.0) -> dict[str, np.ndarray]:
    """Plausible episode arrays; goals close enough that the sparse reward takes both values.
    observation[:, 3] = `marker` tells tests which batch of episodes a transition came from."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    obs = rng.normal(0, 0.05, (t + 1, spec.obs_dim)).astype(np.float32) + 1.0
    obs[:, 3] = marker
    ag = (obs[:, 0:3] + rng.normal(0, 0.04, (t + 1, 3))).astype(np.float32)
    goal = np.repeat(ag[-1:] + rng.normal(0, 0.04, (1, 3)), t, axis=0).astype(np.float32)
    if not spec.has_object:
        ag = obs[:, 0:3].copy()
    action = rng.uniform(-1, 1, (t, spec.act_dim)).astype(np.float32)
    success = (np.linalg.norm(ag[1:] - goal, axis=-1) < 0.05).astype(np.float32)
    return {"observation": obs, "achieved_goal": ag, "desired_goal": goal, "action": action, "is_success": success}


def coded_arrays(episode_id: int, env_id: str = "FetchPush-v4") -> dict[str, np.ndarray]:
    """Arrays whose values encode (episode, t): achieved_goal[t] = (episode, t, 1),
    desired_goal[t] = (episode, t, -1), observation[t, 0:3] = (episode, t, 7), action[t, 0] = t."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    steps = np.arange(t + 1, dtype=np.float32)
    obs = np.zeros((t + 1, spec.obs_dim), np.float32)
    obs[:, 0], obs[:, 1], obs[:, 2] = episode_id, steps, 7
    ag = np.stack([np.full(t + 1, episode_id), steps, np.ones(t + 1)], axis=1).astype(np.float32)
    goal = np.stack([np.full(t, episode_id), steps[:t], -np.ones(t)], axis=1).astype(np.float32)
    action = np.zeros((t, spec.act_dim), np.float32)
    action[:, 0] = steps[:t]
    return {
        "observation": obs,
        "achieved_goal": ag,
        "desired_goal": goal,
        "action": action,
        "is_success": np.zeros(t, np.float32),
    }


def make_episode(
    arrays: dict[str, np.ndarray],
    env_id: str = "FetchPush-v4",
    actor_id: str = "a-0",
    index: int = 0,
    restarts: int = 0,
) -> Episode:
    """An Episode message of `arrays` (no check: bad arrays make bad episodes)."""
    ep = Episode(env_id=env_id, actor_id=actor_id, episode_index=index, phase=DENSE, restarts=restarts)
    for name, array in arrays.items():
        codec.encode(array, getattr(ep, name))
    return ep


def pushed_episode(
    start: tuple[float, float, float], end: tuple[float, float, float], goal: tuple[float, float, float]
) -> Episode:
    """A FetchPush episode whose object goes from `start` to `end` in a straight line, its goal
    at `goal` (is_success where the object is within 5 cm of it)."""
    arrays = random_arrays(np.random.default_rng(0))
    t = env_spec("FetchPush-v4").episode_steps
    path = np.linspace(start, end, t + 1).astype(np.float32)
    arrays["achieved_goal"] = path
    arrays["desired_goal"] = np.repeat(np.float32([goal]), t, axis=0)
    arrays["is_success"] = (np.linalg.norm(path[1:] - np.float32(goal), axis=-1) < 0.05).astype(np.float32)
    return make_episode(arrays)


# -- actor weights: a hand-built FetchReach expert --------------------------------------


_REACH = env_spec("FetchReach-v4")
CENTRE = np.array([1.3, 0.75, 0.55], np.float32)
SCALE = 0.2
"""The expert's normalisers: FetchReach positions are CENTRE + SCALE * (normalised value)."""


def normalizer_state(mean: np.ndarray, std: np.ndarray, clip: float = 5.0) -> NormalizerState:
    """A NormalizerState message of these statistics."""
    state = NormalizerState(count=100, clip=clip)
    codec.encode(np.asarray(mean, np.float32), state.mean)
    codec.encode(np.asarray(std, np.float32), state.std)
    return state


def expert_actor(gain: float = 10.0) -> Actor:
    """A hand-built FetchReach policy tanh(gain * (goal - gripper)), written as the ReLU MLP the
    learner would send, behind the normalisers of `expert_weights` (so it only works if the
    actor applies them as the learner does)."""
    import torch

    from d2sr.core.networks import Actor

    actor = Actor(_REACH.obs_dim, _REACH.goal_dim, _REACH.act_dim, (6, 6))
    first, second, out = actor.net[0], actor.net[2], actor.net[4]
    w1 = torch.zeros(6, _REACH.obs_dim + _REACH.goal_dim)
    b1 = torch.zeros(6)
    for i in range(3):
        # z_i = goal_i - grip_i = SCALE * goal_n_i + CENTRE_i - (SCALE * obs_n_i + CENTRE_i)
        for sign, row in ((1.0, i), (-1.0, 3 + i)):
            w1[row, _REACH.obs_dim + i] = sign * gain * SCALE
            w1[row, i] = -sign * gain * SCALE
            b1[row] = 0.0
    w3 = torch.zeros(_REACH.act_dim, 6)
    for i in range(3):
        w3[i, i], w3[i, 3 + i] = 1.0, -1.0
    with torch.no_grad():
        first.weight.copy_(w1)
        first.bias.copy_(b1)
        second.weight.copy_(torch.eye(6))
        second.bias.zero_()
        out.weight.copy_(w3)
        out.bias.zero_()
    return actor


def expert_weights(
    run: str, version: int, *, actor: Actor | None = None, env_id: str = "FetchReach-v4"
) -> PolicyWeights:
    """PolicyWeights of `actor` (by default expert_actor()) behind normalisers that map FetchReach
    positions around CENTRE by SCALE."""
    from d2sr.core.networks import actor_to_proto

    spec = env_spec(env_id)
    weights = PolicyWeights(run=run, env_id=env_id, version=version, phase=DENSE, updates=version * 10)
    actor_to_proto(actor if actor is not None else expert_actor(), weights)
    obs_mean = np.zeros(spec.obs_dim, np.float32)
    obs_std = np.ones(spec.obs_dim, np.float32)
    obs_mean[:3], obs_std[:3] = CENTRE, SCALE
    weights.observation_normalizer.CopyFrom(normalizer_state(obs_mean, obs_std))
    weights.goal_normalizer.CopyFrom(normalizer_state(CENTRE, np.full(3, SCALE, np.float32)))
    return weights


def expert_action(observation: np.ndarray, goal: np.ndarray, gain: float = 10.0) -> np.ndarray:
    """What expert_weights must make the actor do: tanh(gain * (goal - gripper)), gripper 0."""
    out = np.zeros((*np.shape(goal)[:-1], 4), np.float32)
    out[..., :3] = np.tanh(gain * (goal - observation[..., :3]))
    return out


# -- a trained run without training -----------------------------------------------------------


def _normalizer_state(mean: np.ndarray, std: np.ndarray, count: int = 1000) -> dict:
    """A learner Normalizer state dict whose statistics are `mean` and `std`."""
    mean, std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    return {"sum": count * mean, "sumsq": count * (std**2 + mean**2), "count": count, "eps": 0.01, "clip": 5.0}


def fake_run(run_dir: Path, env_id: str = "FetchReach-v4", obs_noise: float = 0.0) -> Path:
    """A run directory with a checkpoint.pt in the learner's layout (the keys evaluate reads) and
    config.yaml: for FetchReach, support's hand-built expert behind its normalisers (so episodes
    succeed); otherwise a random paper-sized (3 x 256) actor."""
    import torch

    from d2sr.core import checkpoint
    from d2sr.core.networks import Actor

    spec = ENVS[env_id]
    run_dir.mkdir(parents=True, exist_ok=True)
    obs_mean, obs_std = np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    goal_mean, goal_std = np.zeros(spec.goal_dim), np.ones(spec.goal_dim)
    if env_id == "FetchReach-v4":
        actor = expert_actor()
        obs_mean[:3], obs_std[:3], goal_mean[:], goal_std[:] = CENTRE, SCALE, CENTRE, SCALE
    else:
        torch.manual_seed(0)
        actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256))
    state = {
        "method": "d2sr",
        "env_id": env_id,
        "config": {"run": "fake", "hidden_sizes": list(actor.hidden_sizes)},
        "td3": {"actor": actor.state_dict(), "critic1": {}},
        "obs_norm": _normalizer_state(obs_mean, obs_std),
        "goal_norm": _normalizer_state(goal_mean, goal_std),
        "progress": {"epoch": 7, "env_steps": 17500, "weights_version": 12, "phase": 2},
    }
    checkpoint.save(checkpoint.path_in(run_dir), state)
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"actor": {"obs_noise": obs_noise}}))
    return run_dir
