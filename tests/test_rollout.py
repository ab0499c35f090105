"""d2sr.core.rollout, the one episode loop: a worker's first episodes are what they were before
the layers' redesign moved the loop out of the actor (values pinned from commit 73cbf5f): the
same seed streams, the same random actions before any weights, the same exploration around a
policy and the same deterministic test episode."""

from __future__ import annotations

import numpy as np
import pytest
from support.data import expert_weights

from d2sr.actor.policy import Exploration, Policy
from d2sr.actor.worker import worker_streams
from d2sr.core.config import ActorConfig
from d2sr.core.envs import env_spec, make_env
from d2sr.core.rollout import collect_episode

PINNED = [  # (env seed, sum of actions, sum of observations, final distance, success)
    (1189363941, -7.49422219209373, 135.3618515608393, 0.20107139647006989, False),  # random, no weights yet
    (969493567, -5.5258646729635075, 124.70682805712542, 0.0726187601685524, False),  # explored around a policy
    (720191634, -4.37901035771938, 126.65053716637513, 0.00046188553096726537, True),  # its test episode
]


def test_a_workers_first_episodes_are_the_pinned_ones() -> None:
    cfg = ActorConfig(run="pin", env="FetchReach-v4", seed=7)
    spec = env_spec(cfg.env)
    rng, train_seeds, eval_seeds = worker_streams(cfg, 0, 0)
    policy = Policy(spec, cfg.run, Exploration.of(cfg), rng)
    env = make_env(cfg.env)
    episodes = [collect_episode(env, spec, policy.act, seed=int(train_seeds.integers(2**31)))]
    policy.offer(expert_weights(cfg.run, 1).SerializeToString())
    policy.commit()
    episodes.append(collect_episode(env, spec, policy.act, seed=int(train_seeds.integers(2**31))))
    test_act = lambda o, g: policy.act(o, g, deterministic=True)  # noqa: E731
    episodes.append(collect_episode(env, spec, test_act, seed=int(eval_seeds.integers(2**31))))
    env.close()
    for episode, (seed, actions, observations, distance, success) in zip(episodes, PINNED, strict=True):
        assert episode is not None and episode.seed == seed
        assert episode.action.astype(np.float64).sum() == pytest.approx(actions, rel=1e-6)
        assert episode.observation.astype(np.float64).sum() == pytest.approx(observations, rel=1e-6)
        assert episode.final_distance == pytest.approx(distance, rel=1e-4, abs=1e-7)
        assert episode.success == success
