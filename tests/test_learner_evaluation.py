"""Unit tests of the learner's evaluation bookkeeping (services/learner/evaluation.py): episodes
split over the actors, their results aggregated."""

from __future__ import annotations

import math

import pytest

from d2sr.learner.evaluation import aggregate, split_episodes
from d2sr.v1.learner_pb2 import EvalResult


def test_split_and_aggregate_eval() -> None:
    assert split_episodes(10, 3) == [4, 3, 3] and split_episodes(10, 1) == [10] and split_episodes(1, 2) == [1, 0]
    results = [
        EvalResult(episodes=3, success_rate=1.0, mean_final_distance=0.01),
        EvalResult(episodes=1, success_rate=0.0, mean_final_distance=0.2),
    ]
    success, distance, n = aggregate(results)
    assert success == pytest.approx(0.75) and distance == pytest.approx((0.03 + 0.2) / 4) and n == 4
    assert math.isnan(aggregate([])[0])
