"""Sample-quality indicators: what the stored episodes are worth to the sparse reward.

The paper leaves "indicators to evaluate the quality of samples" to future work (section VI-C);
the replay measures two for free from the raw goals it stores, for every inserted episode:

- moved:   the object moved, i.e. the achieved goal (the object's position) is displaced by more
           than the success threshold between the first and the last step. Undefined, and left
           out, for an env without an object (FetchReach: the achieved goal is the gripper).
- reached: the episode ended at the desired goal, i.e. the sparse reward's success at the last
           step (is_success[T-1]).

They are counted per reward phase the episode was inserted in (loaded episodes with their
recorded phase), cumulatively: the switch trigger `samples` reads the dense phase's counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from google.protobuf.internal.containers import RepeatedCompositeFieldContainer

from d2sr.core.envs import EnvSpec
from d2sr.v1.replay_pb2 import PhaseQuality


@dataclass(frozen=True)
class EpisodeQuality:
    moved: bool | None
    """None where the env has no object."""
    reached: bool


def episode_quality(achieved_goal: np.ndarray, success: np.ndarray, spec: EnvSpec) -> EpisodeQuality:
    """The indicators of one episode: achieved_goal [T+1, goal], success [T] (0/1)."""
    moved = None
    if spec.has_object:
        moved = bool(np.linalg.norm(achieved_goal[-1] - achieved_goal[0]) > spec.distance_threshold)
    return EpisodeQuality(moved=moved, reached=bool(success[-1]))


@dataclass
class PhaseCounts:
    episodes: int = 0
    moved: int = 0
    reached: int = 0


@dataclass
class QualityCounts:
    """Cumulative counts per reward phase of insertion."""

    has_object: bool = True
    by_phase: dict[int, PhaseCounts] = field(default_factory=dict)

    def add(self, phase: int, quality: EpisodeQuality) -> None:
        counts = self.by_phase.setdefault(phase, PhaseCounts())
        counts.episodes += 1
        counts.moved += int(bool(quality.moved))
        counts.reached += int(quality.reached)

    def to_proto(self, out: RepeatedCompositeFieldContainer[PhaseQuality]) -> None:
        """One PhaseQuality per phase, in phase order, appended to the repeated field `out`."""
        for phase in sorted(self.by_phase):
            counts = self.by_phase[phase]
            entry = out.add(phase=phase, episodes=counts.episodes, reached=counts.reached)  # type: ignore[arg-type]
            if self.has_object:
                entry.moved = counts.moved
