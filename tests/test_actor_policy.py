"""Actor unit tests in-process: weights checks, exploration, episode collection with a real
MuJoCo env, and the supervisor's back-off. The hand-built expert is in support/data.py."""

from __future__ import annotations

from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from support.data import CENTRE, expert_action, expert_weights, normalizer_state

from d2sr.actor.policy import Exploration, Policy, WeightsError, explore, load_weights
from d2sr.actor.supervisor import FIRST_BACKOFF_S, STABLE_S, next_backoff
from d2sr.core import codec
from d2sr.core.envs import env_spec, make_env
from d2sr.core.methods import DENSE
from d2sr.core.networks import Actor
from d2sr.core.rollout import collect_episode
from d2sr.v1.learner_pb2 import PolicyWeights
from d2sr.v1.tensor_pb2 import RewardPhase

REACH = env_spec("FetchReach-v4")
NO_EXPLORATION = Exploration(0.0, 0.0)


def policy(exploration: Exploration = NO_EXPLORATION, seed: int = 0) -> Policy:
    return Policy(REACH, "r", exploration, np.random.default_rng(seed))


def test_policy_acts_with_accepted_weights() -> None:
    p = policy()
    assert p.version == 0 and p.phase == RewardPhase.REWARD_PHASE_UNSPECIFIED
    p.offer(expert_weights("r", 3).SerializeToString())
    assert p.version == 0, "staged weights are used only from the next commit"
    assert p.commit() is not None and p.version == 3 and p.phase == DENSE
    rng = np.random.default_rng(1)
    obs = rng.normal(0, 0.05, (20, REACH.obs_dim)).astype(np.float32)
    obs[:, :3] += CENTRE
    goal = (CENTRE + rng.normal(0, 0.05, (20, 3))).astype(np.float32)
    for o, g in zip(obs, goal, strict=True):
        np.testing.assert_allclose(p.act(o, g, deterministic=True), expert_action(o, g), atol=1e-5)


def test_before_weights_actions_are_uniform_random() -> None:
    p = policy(seed=3)
    actions = np.stack([p.act(np.zeros(10), np.zeros(3)) for _ in range(2000)])
    assert actions.dtype == np.float32 and actions.shape == (2000, 4)
    assert actions.min() >= -1.0 and actions.max() <= 1.0
    assert abs(actions.mean()) < 0.05 and abs(actions.std() - 1 / np.sqrt(3)) < 0.03


def _bad(mutate: object) -> bytes:
    w = expert_weights("r", 5)
    mutate(w)  # type: ignore[operator]
    return w.SerializeToString()


def _nan(w: PolicyWeights) -> None:
    arr = codec.decode(w.actor[0].tensor, "w").copy()
    arr[0, 0] = np.nan
    codec.encode(arr, w.actor[0].tensor)


def _wrong_shape(w: PolicyWeights) -> None:
    codec.encode(np.zeros((6, 7), np.float32), w.actor[0].tensor)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xff\xff garbage", "unparsable"),
        (expert_weights("other", 5).SerializeToString(), "other_run"),
        (expert_weights("r", 5, actor=Actor(25, 3, 4, (6, 6)), env_id="FetchPush-v4").SerializeToString(), "other_env"),
        (expert_weights("r", 2).SerializeToString(), "stale_version"),
        (expert_weights("r", 3).SerializeToString(), "stale_version"),
        (_bad(_nan), "non_finite"),
        (_bad(_wrong_shape), "bad_shape"),
        (_bad(lambda w: w.hidden_sizes.__setitem__(0, 7)), "bad_shape"),
        (_bad(lambda w: w.ClearField("goal_normalizer")), "bad_dtype"),
        (_bad(lambda w: w.observation_normalizer.CopyFrom(normalizer_state(np.zeros(9), np.ones(9)))), "bad_shape"),
        (_bad(lambda w: w.goal_normalizer.CopyFrom(normalizer_state(np.zeros(3), np.zeros(3)))), "bad_value"),
    ],
)
def test_bad_weights_rejected_with_reason(payload: bytes, reason: str) -> None:
    p = policy()
    p.offer(expert_weights("r", 3).SerializeToString())
    p.commit()
    before = p.weights
    with pytest.raises(WeightsError) as err:
        p.offer(payload)
    assert err.value.reason == reason
    assert p.commit() is None and p.weights is before and p.version == 3


def test_reaching_pushes_weights_must_match_env() -> None:
    with pytest.raises(WeightsError) as err:
        load_weights(
            expert_weights("r", 1).SerializeToString(), run="r", spec=env_spec("FetchPush-v4"), current_version=0
        )
    assert err.value.reason == "other_env"


def test_exploration_noise_clip_and_random_share() -> None:
    rng = np.random.default_rng(0)
    zeros = np.stack([explore(np.zeros(4, np.float32), Exploration(0.2, 0.0), rng) for _ in range(5000)])
    assert abs(zeros.std() - 0.2) < 0.01 and abs(zeros.mean()) < 0.01
    edge = np.stack([explore(np.ones(4, np.float32), Exploration(0.2, 0.0), rng) for _ in range(2000)])
    assert edge.max() <= 1.0 and (edge == 1.0).mean() > 0.4  # half the noise is clipped away
    half = np.stack([explore(np.full(4, 0.5, np.float32), Exploration(0.0, 0.3), rng) for _ in range(5000)])
    random_share = (half != 0.5).any(axis=1).mean()
    assert abs(random_share - 0.3) < 0.03
    assert half.min() >= -1.0 and half.max() <= 1.0


def test_deterministic_mode_has_no_noise() -> None:
    p = policy(Exploration(0.2, 0.3))
    p.offer(expert_weights("r", 1).SerializeToString())
    p.commit()
    o, g = np.r_[CENTRE, np.zeros(7)].astype(np.float32), CENTRE + 0.02
    mean = expert_action(o, g)
    assert all(np.allclose(p.act(o, g, deterministic=True), mean, atol=1e-5) for _ in range(50))
    noisy = np.stack([p.act(o, g) for _ in range(200)])
    assert not np.allclose(noisy, mean, atol=1e-3)


@pytest.fixture(scope="module")
def reach_env() -> Iterator[gym.Env]:
    env = make_env("FetchReach-v4")
    yield env
    env.close()


def test_collect_episode_matches_the_env(reach_env: gym.Env) -> None:
    rng = np.random.default_rng(0)
    ep = collect_episode(reach_env, REACH, lambda o, g: 3.0 * rng.uniform(-1, 1, 4), seed=11)
    assert ep is not None
    steps = REACH.episode_steps
    assert ep.observation.shape == (steps + 1, 10) and ep.achieved_goal.shape == (steps + 1, 3)
    assert ep.desired_goal.shape == (steps, 3) and ep.action.shape == (steps, 4) and ep.is_success.shape == (steps,)
    assert all(a.dtype == np.float32 for a in (ep.observation, ep.achieved_goal, ep.desired_goal, ep.action))
    assert ep.action.min() >= -1.0 and ep.action.max() <= 1.0 and (np.abs(ep.action) == 1.0).any()
    # FetchReach: the achieved goal is the gripper position, observation[0:3].
    np.testing.assert_allclose(ep.observation[:, :3], ep.achieved_goal, atol=1e-6)
    assert np.ptp(ep.observation[:, :3], axis=0).max() > 0.01  # the gripper moved
    dist = np.linalg.norm(ep.achieved_goal[1:] - ep.desired_goal, axis=-1)
    np.testing.assert_array_equal(ep.is_success, (dist < 0.05).astype(np.float32))
    assert (ep.desired_goal == ep.desired_goal[0]).all()


def test_collect_episode_with_expert_succeeds(reach_env: gym.Env) -> None:
    p = policy()
    p.offer(expert_weights("r", 1).SerializeToString())
    p.commit()
    for seed in range(3):
        ep = collect_episode(reach_env, REACH, lambda o, g: p.act(o, g, deterministic=True), seed=seed)
        assert ep is not None and ep.success and ep.final_distance < 0.05
        np.testing.assert_array_equal(ep.is_success[-1], 1.0)


def test_obs_noise_is_uniform_on_observation_and_achieved_goal(reach_env: gym.Env) -> None:
    def still(o: np.ndarray, g: np.ndarray) -> np.ndarray:
        return np.full(4, 0.3, np.float32)

    clean = collect_episode(reach_env, REACH, still, seed=5)
    noisy = collect_episode(reach_env, REACH, still, seed=5, obs_noise=0.01, rng=np.random.default_rng(1))
    assert clean is not None and noisy is not None
    for a, b in ((clean.observation, noisy.observation), (clean.achieved_goal, noisy.achieved_goal)):
        diff = b - a
        assert np.abs(diff).max() <= 0.01 + 1e-6 and np.abs(diff).mean() > 0.003
    np.testing.assert_array_equal(clean.desired_goal, noisy.desired_goal)
    np.testing.assert_array_equal(clean.is_success, noisy.is_success)  # success is the env's own


def test_collect_episode_stops_without_a_partial_episode(reach_env: gym.Env) -> None:
    calls = iter(range(1000))
    ep = collect_episode(reach_env, REACH, lambda o, g: np.zeros(4), seed=0, should_stop=lambda: next(calls) >= 10)
    assert ep is None


def test_restart_backoff_doubles_caps_and_resets() -> None:
    current, waits = FIRST_BACKOFF_S, []
    for _ in range(7):
        wait, current = next_backoff(current, ran_s=1.0, max_s=10.0)
        waits.append(wait)
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert next_backoff(current, ran_s=STABLE_S + 1, max_s=10.0) == (0.5, 1.0)
