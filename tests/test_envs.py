from __future__ import annotations

import numpy as np
import pytest

from d2sr.core.envs import ENVS, UnknownEnvError, env_spec, make_env


@pytest.mark.parametrize("env_id", list(ENVS))
def test_specs_match_the_real_envs(env_id: str) -> None:
    spec = env_spec(env_id)
    env = make_env(env_id)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (spec.obs_dim,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (spec.goal_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert env.spec.max_episode_steps == spec.episode_steps
    assert env.unwrapped.distance_threshold == spec.distance_threshold
    # spec.gripper are the gripper's columns; FetchReach's achieved goal is the gripper itself.
    grip = env.unwrapped._utils.get_site_xpos(env.unwrapped.model, env.unwrapped.data, "robot0:grip")
    np.testing.assert_allclose(obs["observation"][slice(*spec.gripper)], grip, atol=1e-6)
    assert spec.has_object == (not np.allclose(obs["achieved_goal"], grip))
    env.close()


def test_unknown_env_names_the_supported_ones() -> None:
    with pytest.raises(UnknownEnvError, match="unknown env 'FetchSlide-v4'; supported: FetchReach-v4"):
        env_spec("FetchSlide-v4")
    with pytest.raises(UnknownEnvError):
        make_env("CartPole-v1")
