"""The method table of the D2SR paper (section VI; docs/design.md §2): what each method does before,
at and after the switch. The replay and the learner both read it; nothing else decides."""

from __future__ import annotations

from dataclasses import dataclass

from d2sr.v1.tensor_pb2 import RewardPhase

DENSE = RewardPhase.REWARD_PHASE_DENSE
SPARSE = RewardPhase.REWARD_PHASE_SPARSE


@dataclass(frozen=True)
class Method:
    name: str
    paper_name: str
    initial_phase: int
    """RewardPhase before any switch."""
    switches: bool
    """Whether the method switches from dense to sparse at all."""
    recompute: bool
    """At the switch, re-reward every stored transition with the sparse reward."""
    reset: bool
    """At the switch, hard-reset actor, critics, targets and optimizers."""


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("dense", "Dense", DENSE, switches=False, recompute=False, reset=False),
        Method("sparse", "Sparse", SPARSE, switches=False, recompute=False, reset=False),
        Method("d2s", "D2S", DENSE, switches=True, recompute=False, reset=False),
        Method("d2s-recompute", "D2S+Sparse Reward", DENSE, switches=True, recompute=True, reset=False),
        Method("d2s-reset", "D2S+Reset Net", DENSE, switches=True, recompute=False, reset=True),
        Method("d2sr", "D2SR", DENSE, switches=True, recompute=True, reset=True),
    )
}


def method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; one of: {', '.join(METHODS)}") from None


def phase_name(phase: int) -> str:
    """'dense' / 'sparse' / 'unspecified' for a RewardPhase value."""
    return RewardPhase.Name(phase).removeprefix("REWARD_PHASE_").lower()


def reward_name(phase: int, dense_reward: str) -> str:
    """The reward-table entry that rewards transitions of `phase`."""
    if phase == DENSE:
        return dense_reward
    if phase == SPARSE:
        return "sparse"
    raise ValueError(f"no reward for phase {phase_name(phase)!r}")
