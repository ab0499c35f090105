"""Preallocated storage of whole episodes (raw goals, no rewards, no next-observation copy).

Each slot holds one episode of T steps: observation and achieved goal have T+1 rows (s_0 ..
s_T), desired goal, action and success have T rows. s_{t+1} is row t+1 of the same slot, so
nothing is duplicated, and rewards are computed on read from the goals (sampler.py). Slots are
a ring: when full, the oldest episode is overwritten (FIFO eviction of whole episodes).

The float arrays are column blocks of one packed array `records` [slots, T+1, obs | ag | g | a]
(row T of g and a is padding): a sampled transition then reads two adjacent rows of one slot
instead of touching four arrays in four places, which is what a large random gather pays for
(TLB and cache misses; about 3x faster for B = 2048 from 1e6 transitions). The padding costs
(goal_dim + act_dim) * 4 / T bytes per transition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from d2sr.core.envs import EnvSpec


@dataclass(frozen=True)
class Shapes:
    """The per-episode shapes of one run."""

    steps: int
    obs_dim: int
    goal_dim: int
    act_dim: int
    has_object: bool = True
    env_id: str = ""

    @classmethod
    def of_env(cls, spec: EnvSpec) -> Shapes:
        return cls(spec.episode_steps, spec.obs_dim, spec.goal_dim, spec.act_dim, spec.has_object, spec.env_id)

    @property
    def raw_bytes_per_transition(self) -> int:
        """float32 (s_t, g_t, a_t, ag_t): what one transition carries without any overhead."""
        return 4 * (self.obs_dim + 2 * self.goal_dim + self.act_dim)


class EpisodeStorage:
    """A FIFO ring of `capacity_transitions // steps` episode slots."""

    def __init__(self, capacity_transitions: int, shapes: Shapes) -> None:
        if shapes.steps < 1:
            raise ValueError(f"episodes need at least one step, got {shapes.steps}")
        slots = capacity_transitions // shapes.steps
        if slots < 1:
            raise ValueError(f"capacity of {capacity_transitions} transitions holds no episode of {shapes.steps} steps")
        self.shapes = shapes
        self.slots = slots
        t = shapes.steps
        o, g, a = shapes.obs_dim, shapes.goal_dim, shapes.act_dim
        self.columns = {"observation": (0, o), "achieved_goal": (o, o + g), "desired_goal": (o + g, o + 2 * g)}
        self.columns["action"] = (o + 2 * g, o + 2 * g + a)
        self.records = np.zeros((slots, t + 1, o + 2 * g + a), np.float32)
        self.flat = self.records.reshape(slots * (t + 1), -1)
        """Row e * (T+1) + t is step t of slot e."""
        self.observation = self.records[:, :, 0:o]
        self.achieved_goal = self.records[:, :, o : o + g]
        self.desired_goal = self.records[:, :t, o + g : o + 2 * g]
        self.action = self.records[:, :t, o + 2 * g : o + 2 * g + a]
        self.success = np.zeros((slots, t), np.uint8)
        self.phase = np.zeros((slots,), np.uint8)
        """RewardPhase each stored episode is rewarded with."""
        self._next = 0
        self._size = 0
        self.inserted_episodes = 0
        self.evicted_episodes = 0

    @property
    def episodes(self) -> int:
        return self._size

    @property
    def transitions(self) -> int:
        return self._size * self.shapes.steps

    @property
    def capacity_transitions(self) -> int:
        return self.slots * self.shapes.steps

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays())

    @property
    def bytes_per_transition(self) -> float:
        return self.nbytes / self.capacity_transitions

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.records, self.success, self.phase)

    def add(
        self,
        observation: np.ndarray,
        achieved_goal: np.ndarray,
        desired_goal: np.ndarray,
        action: np.ndarray,
        success: np.ndarray,
        phase: int,
    ) -> int:
        """Store one episode (arrays already checked against the shapes); returns its slot."""
        slot = self._next
        self.observation[slot] = observation
        self.achieved_goal[slot] = achieved_goal
        self.desired_goal[slot] = desired_goal
        self.action[slot] = action
        self.success[slot] = success
        self.phase[slot] = phase
        self._next = (slot + 1) % self.slots
        if self._size == self.slots:
            self.evicted_episodes += 1
        else:
            self._size += 1
        self.inserted_episodes += 1
        return slot

    def set_all_phases(self, phase: int) -> int:
        """Re-reward every stored episode with `phase`; returns how many changed."""
        stored = self.phase[: self._size]
        changed = int(np.count_nonzero(stored != phase))
        stored[:] = phase
        return changed

    def phase_counts(self) -> dict[int, int]:
        values, counts = np.unique(self.phase[: self._size], return_counts=True)
        return {int(v): int(c) for v, c in zip(values, counts, strict=True)}

    def oldest_first(self) -> np.ndarray:
        """Slot indices of the stored episodes, oldest first."""
        if self._size < self.slots:
            return np.arange(self._size)
        return (np.arange(self.slots) + self._next) % self.slots

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the storage (arrays are copies)."""
        return {
            "shapes": self.shapes,
            "next": self._next,
            "size": self._size,
            "inserted_episodes": self.inserted_episodes,
            "evicted_episodes": self.evicted_episodes,
            **{name: a.copy() for name, a in zip(_ARRAY_NAMES, self._arrays(), strict=True)},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["shapes"] != self.shapes:
            raise ValueError(f"state of shapes {state['shapes']} does not fit storage of {self.shapes}")
        for name, array in zip(_ARRAY_NAMES, self._arrays(), strict=True):
            if state[name].shape != array.shape:
                raise ValueError(f"{name}: shape {state[name].shape}, storage has {array.shape}")
            array[...] = state[name]
        self._next = int(state["next"])
        self._size = int(state["size"])
        self.inserted_episodes = int(state["inserted_episodes"])
        self.evicted_episodes = int(state["evicted_episodes"])


_ARRAY_NAMES = ("records", "success", "phase")
