"""d2sr.core.target_clip with a dense reward plug-in: its rows are clipped to the return range
of the bounds it gives, and not at all (said in the log) when it gives none."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.target_clip import TargetClip

PLUGIN = """
def bounded(*, observation, achieved_goal, desired_goal):
    return observation[:, 0]
bounded.low, bounded.high = -1.0, 3.0

def unbounded(*, observation, achieved_goal, desired_goal):
    return observation[:, 0]
"""


@pytest.fixture
def plugin_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "clip_rewards.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))


def test_a_plugins_bounds_clip_its_rows_and_none_means_no_clip(
    plugin_module: None, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        clip = TargetClip.of("reward", "clip_rewards:bounded", gamma=0.98)
    assert "gives no bounds" not in caplog.text
    assert (clip.low[DENSE], clip.high[DENSE]) == pytest.approx((-50.0, 150.0))
    assert (clip.low[SPARSE], clip.high[SPARSE]) == pytest.approx((-50.0, 0.0))  # the sparse phase as ever
    with caplog.at_level(logging.WARNING):
        open_ended = TargetClip.of("reward", "clip_rewards:unbounded", gamma=0.98)
    assert open_ended.low[DENSE] == -math.inf and open_ended.high[DENSE] == math.inf
    assert "dense reward clip_rewards:unbounded gives no bounds" in caplog.text
    low, high = open_ended.bounds(np.array([DENSE, SPARSE]))
    assert list(high) == [math.inf, 0.0]
