"""The reward table of docs/design.md §1, checked against hand formulas and the real Fetch env."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from d2sr.core.envs import env_spec, make_env
from d2sr.core.rewards import REWARDS, distances, reward

finite = st.floats(-3.0, 3.0, allow_nan=False, width=32)
FETCH = env_spec("FetchPush-v4").distance_threshold  # the threshold comes from the env spec


def points(n: int) -> st.SearchStrategy[np.ndarray]:
    return arrays(np.float32, (n, 3), elements=finite)


def test_table_names_and_bounds() -> None:
    assert set(REWARDS) == {"r1", "r2", "r3", "r4", "sparse"}
    assert reward("sparse").return_range(0.98) == pytest.approx((-50.0, 0.0))
    assert reward("r3").return_range(0.98) == pytest.approx((0.0, 100.0))
    low, high = reward("r1").return_range(0.98)
    assert low == -math.inf and high == 0.0
    with pytest.raises(ValueError, match="unknown reward 'r9'"):
        reward("r9")


def test_single_values_by_hand() -> None:
    grip = np.array([[0.0, 0.0, 0.0]])
    obj = np.array([[0.3, 0.4, 0.0]])  # d1 = 0.5
    goal = np.array([[0.3, 0.4, 0.12]])  # d2 = 0.12
    assert reward("r1")(grip, obj, goal, threshold=FETCH)[0] == pytest.approx(-0.12)
    assert reward("r2")(grip, obj, goal, threshold=FETCH)[0] == pytest.approx(-0.62)
    assert reward("r3")(grip, obj, goal, threshold=FETCH)[0] == pytest.approx(
        2 - math.tanh(0.5) - math.tanh(0.12), rel=1e-6
    )
    assert reward("r4")(grip, obj, goal, threshold=FETCH)[0] == pytest.approx(1 - 0.62)
    assert reward("sparse")(grip, obj, goal, threshold=FETCH)[0] == -1.0
    near = obj + np.array([[0.0, 0.0, 0.049]])
    assert reward("sparse")(grip, obj, near, threshold=FETCH)[0] == 0.0


@given(points(7), points(7), points(7))
def test_vectorised_matches_formulas(grip: np.ndarray, obj: np.ndarray, goal: np.ndarray) -> None:
    d1 = np.sqrt(((grip.astype(np.float64) - obj) ** 2).sum(-1))
    d2 = np.sqrt(((obj.astype(np.float64) - goal) ** 2).sum(-1))
    expected = {
        "r1": -d2,
        "r2": -d1 - d2,
        "r3": (1 - np.tanh(d1)) + (1 - np.tanh(d2)),
        "r4": 1 - d1 - d2,
        "sparse": np.where(d2 > 0.05, -1.0, 0.0),
    }
    for name, want in expected.items():
        got = reward(name)(grip, obj, goal, threshold=FETCH)
        assert got.shape == (7,) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=name)
        r = REWARDS[name]
        assert np.all(got >= r.low - 1e-6) and np.all(got <= r.high + 1e-6)


@given(points(5), points(5))
def test_reach_has_no_object_distance(grip: np.ndarray, goal: np.ndarray) -> None:
    d1, d2 = distances(grip + 1.0, grip, goal, has_object=False)
    assert np.all(d1 == 0.0)
    np.testing.assert_allclose(
        reward("r2")(grip, grip, goal, has_object=False, threshold=FETCH), -d2.astype(np.float32), rtol=1e-5
    )


def test_sparse_threshold_is_the_env_specs() -> None:
    grip = np.zeros((1, 3))
    obj = np.array([[0.3, 0.4, 0.0]])
    goal = obj + np.array([[0.0, 0.0, 0.08]])  # d2 = 0.08: outside Fetch's 5 cm, inside 10 cm
    assert env_spec("FetchPush-v4").distance_threshold == 0.05
    assert reward("sparse")(grip, obj, goal, threshold=FETCH)[0] == -1.0
    assert reward("sparse")(grip, obj, goal, threshold=0.1)[0] == 0.0
    assert (
        reward("r3")(grip, obj, goal, threshold=0.1)[0] == reward("r3")(grip, obj, goal, threshold=FETCH)[0]
    )  # dense: no threshold


def test_empty_batch() -> None:
    empty = np.zeros((0, 3), np.float32)
    for r in REWARDS.values():
        assert r(empty, empty, empty, threshold=FETCH).shape == (0,)


def _rollout(env_id: str, steps: int = 120) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env = make_env(env_id)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    grips, achieved, goals = [], [], []
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        grips.append(obs["observation"][:3])
        achieved.append(obs["achieved_goal"])
        # Goals near the object too, so both sparse outcomes occur.
        goals.append(obs["desired_goal"] if rng.random() < 0.5 else obs["achieved_goal"] + rng.uniform(-0.04, 0.04, 3))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.array(grips), np.array(achieved), np.array(goals)


def test_sparse_and_r1_equal_the_env_compute_reward() -> None:
    grip, achieved, goal = _rollout("FetchPush-v4")
    sparse_env = make_env("FetchPush-v4").unwrapped
    dense_env = make_env("FetchPush-v4", reward_type="dense").unwrapped
    sparse = reward("sparse")(grip, achieved, goal, threshold=FETCH)
    assert {0.0, -1.0} <= set(np.unique(sparse).tolist())
    np.testing.assert_array_equal(sparse, sparse_env.compute_reward(achieved, goal, {}))
    np.testing.assert_allclose(
        reward("r1")(grip, achieved, goal, threshold=FETCH), dense_env.compute_reward(achieved, goal, {}), rtol=1e-5
    )
