"""The TD target clip (`--target-clip`): the bounds each transition's TD target is clipped to.

A target r + gamma * Q' can never leave the discounted return range of the reward that
produced r, so clipping to it only removes critic over- and under-shoot. Which range:

- `reward` (default): each transition's own reward. Rows of one batch differ after a D2S or
  D2S + Reset switch, where old episodes keep their dense reward on read: their targets stay
  in the dense range (e.g. [0, 100] for R_d^3) while new rows live in [-1/(1-gamma), 0].
- `sparse`: every target to the sparse range [-1/(1-gamma), 0], the dense phase included, as
  the authors' released code does (DRLib, D2SSR/td3_per_her.py). With a positive dense reward
  (R_d^3, R_d^4) that cuts every dense target at 0.
- `none`: no clip.

A dense reward plug-in bounds its rows only if it says how (its `low` and `high` attributes,
d2sr.core.plugins); without them its rows are not clipped, and `TargetClip.of` logs so.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from d2sr.core.methods import DENSE, SPARSE, reward_name
from d2sr.core.rewards import PluginReward, reward

log = logging.getLogger(__name__)

TargetClipMode = Literal["reward", "sparse", "none"]
TARGET_CLIP_MODES: tuple[str, ...] = TargetClipMode.__args__  # type: ignore[attr-defined]


@dataclass(frozen=True)
class TargetClip:
    """Lower and upper target bound per RewardPhase value (index), +-inf where unbounded."""

    mode: str
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def of(cls, mode: str, dense_reward: str, gamma: float) -> TargetClip:
        if mode not in TARGET_CLIP_MODES:
            raise ValueError(f"unknown target clip {mode!r}; one of: {', '.join(TARGET_CLIP_MODES)}")
        low = np.full(max(DENSE, SPARSE) + 1, -np.inf, np.float32)
        high = np.full_like(low, np.inf)
        for phase in (DENSE, SPARSE):
            if mode == "none":
                continue
            name = "sparse" if mode == "sparse" else reward_name(phase, dense_reward)
            fn = reward(name)
            low[phase], high[phase] = fn.return_range(gamma)
            if isinstance(fn, PluginReward) and not fn.plugin.bounded:
                log.warning(
                    "dense reward %s gives no bounds (no low or high attribute): the TD targets of its rows are "
                    "not clipped",
                    name,
                )
        return cls(mode, low, high)

    def bounds(self, reward_phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """([B] low, [B] high) for rows rewarded in `reward_phase` ([B] RewardPhase values)."""
        index = np.asarray(reward_phase, dtype=np.intp)
        return self.low[index], self.high[index]
