"""Uniform transition sampling with HER "future" relabelling and rewards computed on read.

A transition (e, t) is drawn uniformly over the stored ones (every episode has T steps, so
episode and step are drawn independently). With probability 1 - 1/(1+k) its goal is replaced
by the achieved goal at t' uniform in [t+1, T] of the same episode (rows of achieved_goal are
s_0 .. s_T). The reward is the one of the episode's stored phase (methods.reward_name),
evaluated at s_{t+1} (`Reward.of_states`: its observation, achieved goal and the goal; the
table's rewards read the gripper columns, `EnvSpec.gripper`, a plug-in gets all of it). The sampler only draws indices; the storage gathers the arrays (storage.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2sr.core.methods import reward_name
from d2sr.core.rewards import reward
from d2sr.replay.storage import EpisodeStorage, Shapes


def relabel_probability(her_k: int) -> float:
    return 1.0 - 1.0 / (1.0 + her_k)


@dataclass(frozen=True)
class HerBatch:
    """A sampled batch of transitions, goals relabelled by HER and rewards computed on read, as
    numpy arrays (`ReplayStateMachine.sample` encodes it as a SampleBatch)."""

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_observation: np.ndarray
    goal: np.ndarray
    next_achieved_goal: np.ndarray
    relabeled: np.ndarray
    reward_phase: np.ndarray
    """[B] uint8 RewardPhase whose reward produced each row (the episode's stored phase)."""
    episode: np.ndarray
    """Slot of each transition (for tests and diagnostics; not sent)."""
    step: np.ndarray
    """t of each transition."""
    future_step: np.ndarray
    """t' whose achieved goal became the goal (-1 where not relabelled)."""

    def __len__(self) -> int:
        return len(self.reward)


class HerSampler:
    """Draws batches from an EpisodeStorage; all randomness comes from its own generator."""

    def __init__(
        self, dense_reward: str, her_k: int = 4, reward_noise: float = 0.0, seed: int | np.random.SeedSequence = 0
    ) -> None:
        if her_k < 0:
            raise ValueError(f"her_k must be >= 0, got {her_k}")
        if reward_noise < 0:
            raise ValueError(f"reward_noise must be >= 0, got {reward_noise}")
        reward(dense_reward)  # fail early on an unknown name or a bad plug-in
        self.dense_reward = dense_reward
        self.her_k = her_k
        self.relabel_p = relabel_probability(her_k)
        self.reward_noise = reward_noise
        self.rng = np.random.default_rng(seed)

    def sample(self, storage: EpisodeStorage, batch_size: int) -> HerBatch:
        if storage.episodes == 0:
            raise ValueError("cannot sample from an empty storage")
        rng = self.rng
        steps = storage.shapes.steps
        ep = rng.integers(0, storage.episodes, size=batch_size)
        t = rng.integers(0, steps, size=batch_size)
        relabeled = rng.random(batch_size) < self.relabel_p
        # t' uniform in [t+1, T]: t+1 + floor(u * (T - t)), T - t >= 1.
        future = t + 1 + (rng.random(batch_size) * (steps - t)).astype(np.int64)
        future = np.minimum(future, steps)  # u < 1 already ensures it; guards float rounding
        tr = storage.gather(ep, t)
        goal = tr.desired_goal  # a fresh gather: relabelled in place
        goal[relabeled] = storage.gather_achieved_goals(ep[relabeled], future[relabeled])
        rewards = self.rewards(tr.next_observation, tr.next_achieved_goal, goal, tr.phase, storage.shapes)
        if self.reward_noise > 0:
            rewards += rng.uniform(-self.reward_noise, self.reward_noise, size=batch_size).astype(np.float32)
        return HerBatch(
            observation=tr.observation,
            action=tr.action,
            reward=rewards,
            next_observation=tr.next_observation,
            goal=goal,
            next_achieved_goal=tr.next_achieved_goal,
            relabeled=relabeled,
            reward_phase=tr.phase.astype(np.uint8, copy=False),
            episode=ep,
            step=t,
            future_step=np.where(relabeled, future, -1),
        )

    def rewards(
        self, observation: np.ndarray, achieved: np.ndarray, goal: np.ndarray, phases: np.ndarray, shapes: Shapes
    ) -> np.ndarray:
        """Reward of each row (float32) by the reward of its phase, from its next `observation`,
        `achieved` goal and `goal`, with the env's facts from `shapes`."""
        present = np.unique(phases)
        if len(present) == 1:  # the common case: no masking copies
            fn = reward(reward_name(int(present[0]), self.dense_reward))
            return fn.of_states(observation, achieved, goal, shapes)
        out = np.empty(len(phases), np.float32)
        for phase in present:
            rows = phases == phase
            fn = reward(reward_name(int(phase), self.dense_reward))
            out[rows] = fn.of_states(observation[rows], achieved[rows], goal[rows], shapes)
        return out
