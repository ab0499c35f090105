"""Unit tests of the feeder's batch decoding (services/learner/feeder.py): strict shapes, each
row's reward phase."""

from __future__ import annotations

import numpy as np
import pytest

from d2sr.core import codec
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, SPARSE
from d2sr.learner.feeder import decode_batch
from d2sr.v1.replay_pb2 import SampleBatch


def sample_batch(b: int, obs_dim: int = 10, goal_dim: int = 3, act_dim: int = 4) -> SampleBatch:
    rng = np.random.default_rng(0)
    msg = SampleBatch(phase=DENSE, phase_epoch=2, inserted_episodes=7, inserted_transitions=350)  # type: ignore[arg-type]
    codec.encode(rng.normal(size=(b, obs_dim)).astype(np.float32), msg.observation)
    codec.encode(rng.normal(size=(b, act_dim)).astype(np.float32), msg.action)
    codec.encode(rng.normal(size=(b,)).astype(np.float32), msg.reward)
    codec.encode(rng.normal(size=(b, obs_dim)).astype(np.float32), msg.next_observation)
    codec.encode(rng.normal(size=(b, goal_dim)).astype(np.float32), msg.goal)
    codec.encode(rng.normal(size=(b, goal_dim)).astype(np.float32), msg.next_achieved_goal)
    codec.encode(np.zeros(b, bool), msg.relabeled)
    return msg


def test_decode_batch_checks_shapes_strictly() -> None:
    spec = env_spec("FetchReach-v4")
    raw = decode_batch(sample_batch(8).SerializeToString(), spec, 8)
    assert raw.obs.shape == (8, 10) and raw.goal.shape == (8, 3) and raw.reward.shape == (8,)
    assert (raw.phase, raw.phase_epoch, raw.inserted_episodes, raw.inserted_transitions) == (DENSE, 2, 7, 350)
    with pytest.raises(codec.CodecError):
        decode_batch(sample_batch(8).SerializeToString(), spec, 16)  # wrong batch size
    with pytest.raises(codec.CodecError):
        decode_batch(sample_batch(8, obs_dim=25).SerializeToString(), spec, 8)  # FetchPush shapes
    bad = sample_batch(8)
    codec.encode(np.full(8, np.nan, np.float32), bad.reward)
    with pytest.raises(codec.CodecError):
        decode_batch(bad.SerializeToString(), spec, 8)
    with pytest.raises(codec.CodecError):
        decode_batch(b"\xff\xff\xff", spec, 8)


def test_decode_batch_reads_each_rows_reward_phase() -> None:
    spec = env_spec("FetchReach-v4")
    assert (decode_batch(sample_batch(4).SerializeToString(), spec, 4).reward_phase == DENSE).all()  # absent
    msg = sample_batch(4)
    codec.encode(np.array([DENSE, SPARSE, SPARSE, DENSE], np.uint8), msg.reward_phase)
    assert decode_batch(msg.SerializeToString(), spec, 4).reward_phase.tolist() == [DENSE, SPARSE, SPARSE, DENSE]
    codec.encode(np.array([DENSE, 7, SPARSE, DENSE], np.uint8), msg.reward_phase)
    with pytest.raises(codec.CodecError, match="reward_phase"):
        decode_batch(msg.SerializeToString(), spec, 4)
    codec.encode(np.array([DENSE, SPARSE], np.uint8), msg.reward_phase)
    with pytest.raises(codec.CodecError, match="reward_phase"):
        decode_batch(msg.SerializeToString(), spec, 4)
