"""Preallocated storage of whole episodes (raw goals, no rewards, no next-observation copy).

Each slot holds one episode of T steps: observation and achieved goal have T+1 rows (s_0 ..
s_T), desired goal, action and success have T rows. s_{t+1} is row t+1 of the same slot, so
nothing is duplicated, and rewards are computed on read from the goals (sampler.py). Slots are
a ring: when full, the oldest episode is overwritten (FIFO eviction of whole episodes).

The float arrays are column blocks of one packed array `records` [slots, T+1, obs | ag | g | a]
(row T of g and a is padding): a sampled transition then reads two adjacent rows of one slot
instead of touching four arrays in four places, which is what a large random gather pays for
(TLB and cache misses; about 3x faster for B = 2048 from 1e6 transitions). The padding costs
(goal_dim + act_dim) * 4 / T bytes per transition. The layout is this module's alone: readers
ask for (episode, step) pairs with `gather` and `gather_achieved_goals`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2sr.core.envs import FETCH_DISTANCE_THRESHOLD, FETCH_GRIPPER, EnvSpec


@dataclass(frozen=True)
class Shapes:
    """The per-episode shapes of one run, and the env facts its rewards on read need (copied
    from the EnvSpec by `of_env`; the defaults are every Fetch task's)."""

    steps: int
    obs_dim: int
    goal_dim: int
    act_dim: int
    has_object: bool = True
    env_id: str = ""
    gripper: tuple[int, int] = FETCH_GRIPPER
    distance_threshold: float = FETCH_DISTANCE_THRESHOLD

    @classmethod
    def of_env(cls, spec: EnvSpec) -> Shapes:
        return cls(
            spec.episode_steps,
            spec.obs_dim,
            spec.goal_dim,
            spec.act_dim,
            spec.has_object,
            spec.env_id,
            spec.gripper,
            spec.distance_threshold,
        )

    @property
    def raw_bytes_per_transition(self) -> int:
        """float32 (s_t, g_t, a_t, ag_t): what one transition carries without any overhead."""
        return 4 * (self.obs_dim + 2 * self.goal_dim + self.act_dim)


@dataclass(frozen=True)
class Transitions:
    """Steps t and t+1 of B (episode, step) pairs, from two row gathers of the packed records.
    Every array is a view of a fresh gather, so a reader may overwrite it (HER relabels the goal
    in place)."""

    observation: np.ndarray
    """[B, obs_dim] s_t"""
    action: np.ndarray
    """[B, act_dim] a_t"""
    desired_goal: np.ndarray
    """[B, goal_dim] g_t"""
    next_observation: np.ndarray
    """[B, obs_dim] s_{t+1}"""
    next_achieved_goal: np.ndarray
    """[B, goal_dim] achieved goal of s_{t+1}"""
    phase: np.ndarray
    """[B] uint8: the RewardPhase each transition's episode is stored with."""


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
        self._obs = slice(0, o)
        self._ag = slice(o, o + g)
        self._goal = slice(o + g, o + 2 * g)
        self._act = slice(o + 2 * g, o + 2 * g + a)
        self.records = np.zeros((slots, t + 1, o + 2 * g + a), np.float32)
        self._flat = self.records.reshape(slots * (t + 1), -1)
        """Row e * (T+1) + t is step t of slot e (`_rows`)."""
        self.observation = self.records[:, :, self._obs]
        self.achieved_goal = self.records[:, :, self._ag]
        self.desired_goal = self.records[:, :t, self._goal]
        self.action = self.records[:, :t, self._act]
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

    # -- reading: the layout stays here; callers pass slots and steps ------------------------

    def _rows(self, episode: np.ndarray, step: np.ndarray) -> np.ndarray:
        return episode * (self.shapes.steps + 1) + step

    def gather(self, episode: np.ndarray, step: np.ndarray) -> Transitions:
        """Transitions (s_t, a_t, g_t, s_{t+1}) of stored slots `episode` [B] at steps `step` [B]
        in [0, T). Indices are not checked (the sampler draws them in range; this is its hot path)."""
        rows = self._rows(episode, step)
        now = np.take(self._flat, rows, axis=0)
        nxt = np.take(self._flat, rows + 1, axis=0)
        return Transitions(
            observation=now[:, self._obs],
            action=now[:, self._act],
            desired_goal=now[:, self._goal],
            next_observation=nxt[:, self._obs],
            next_achieved_goal=nxt[:, self._ag],
            phase=self.phase[episode],
        )

    def gather_achieved_goals(self, episode: np.ndarray, step: np.ndarray) -> np.ndarray:
        """[B, goal_dim] achieved goal of slots `episode` at steps `step` in [0, T] (a fresh array)."""
        return np.take(self._flat, self._rows(episode, step), axis=0)[:, self._ag]
