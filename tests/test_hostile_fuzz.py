"""Property-based fuzzing (hypothesis) of every decoder that takes input from the wire, run
in-process: structured mutations of valid Episode / SampleRequest / SetPhase / ControlRequest /
PolicyWeights / SampleBatch payloads, then byte-level damage (truncation, flips, insertions).

Each target is checked against an independent oracle (plain numpy / protobuf; the episode
oracle is in support/oracles.py), never against itself: a payload is accepted exactly when the oracle
says it is valid, a rejection is counted under the reason the oracle predicts, and stored
state never changes on a rejection. Any other exception is a failure (a service would log it or die on it).
"""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from support.hostile import damaged, mutate_tensor, varint
from support.oracles import episode_fields, oracle_episode

from d2sr.actor.policy import WeightsError, load_weights
from d2sr.core import codec
from d2sr.core.config import LearnerConfig, ReplayConfig
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.networks import Actor, actor_to_proto
from d2sr.learner.control import MAX_CONTROL_BYTES, Control
from d2sr.learner.feeder import decode_batch
from d2sr.replay.state_machine import MAX_REQUEST_BYTES, ReplayStateMachine, RequestError
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest, NormalizerState, PolicyWeights
from d2sr.v1.replay_pb2 import SampleBatch, SampleRequest, SetPhase
from d2sr.v1.tensor_pb2 import Tensor

ENV = "FetchReach-v4"
SPEC = env_spec(ENV)
T = SPEC.episode_steps
FIELDS = episode_fields(ENV)
FUZZ = settings(
    max_examples=500,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
    derandomize=True,  # CI runs the same examples every time; the wire test adds random ones
)
SPECIAL = [math.nan, math.inf, -math.inf, 0.5, 2.0, -1.0, 1e38, -0.0]

# -- byte-level damage, applied after the structured mutations ------------------------------

damage = st.one_of(
    st.none(),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
    st.tuples(st.just("flip"), st.floats(0.0, 1.0), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=16)),
)


# -- episodes ----------------------------------------------------------------------------


def valid_arrays(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {name: rng.normal(size=shape).astype(np.float32) for name, shape in FIELDS.items()}
    out["is_success"] = rng.integers(0, 2, T).astype(np.float32)
    out["action"] = np.clip(out["action"], -1, 1)
    return out


tensor_mutation = st.one_of(
    st.tuples(st.just("dtype"), st.integers(-2, 9)),
    st.tuples(st.just("shape"), st.lists(st.integers(-(2**40), 2**40) | st.integers(0, 60), max_size=4)),
    st.tuples(st.just("data_cut"), st.integers(1, 64)),
    st.tuples(st.just("data_add"), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("value"), st.integers(0, 10**6), st.sampled_from(SPECIAL)),
    st.tuples(
        st.just("as_float64"),
    ),
)
tensor_of_episode = st.tuples(st.just("tensor"), st.sampled_from(list(FIELDS)), tensor_mutation)
episode_mutation = st.one_of(
    tensor_of_episode,
    tensor_of_episode,
    tensor_of_episode,
    st.tuples(st.just("env"), st.sampled_from([ENV, "FetchPush-v4", "CartPole-v1", "", "Fetch\x00Reach", "é" * 9])),
    st.tuples(st.just("actor"), st.sampled_from(["f-0", "f-1", "", "f-0/x"])),
    st.tuples(st.just("clear"), st.sampled_from(list(FIELDS))),
)


def episode_payload(seed: int, mutations: list[tuple], how: tuple | None) -> bytes:
    ep = Episode(env_id=ENV, actor_id="f-0", episode_index=seed, phase=DENSE)  # type: ignore[arg-type]
    for name, array in valid_arrays(seed).items():
        codec.encode(array, getattr(ep, name))
    for mutation in mutations:
        if mutation[0] == "tensor":
            mutate_tensor(getattr(ep, mutation[1]), mutation[2])
        elif mutation[0] == "env":
            ep.env_id = mutation[1]
        elif mutation[0] == "actor":
            ep.actor_id = mutation[1]
        else:
            ep.ClearField(mutation[1])
    return damaged(ep.SerializeToString(), how)


def storage_digest(core: ReplayStateMachine) -> str:
    s = core.storage
    assert s is not None
    h = hashlib.sha256()
    for part in (s.records, s.success, s.phase, np.array([s.episodes, s.inserted_episodes])):
        h.update(part.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def replay_core() -> ReplayStateMachine:
    cfg = ReplayConfig(
        run="fuzz", env=ENV, capacity=20 * T, min_size_to_sample=0, rate_limit=False, max_payload_bytes=40_000
    )
    return ReplayStateMachine(cfg)


@FUZZ
@given(
    seed=st.integers(0, 2**16),
    mutations=st.lists(episode_mutation, max_size=3),
    how=damage,
    key_actor=st.sampled_from(["f-0"] * 7 + ["f-1"]),
    pad=st.sampled_from([0] * 7 + [50_000]),
)
def test_replay_ingest_matches_the_contract_oracle(
    replay_core: ReplayStateMachine, seed: int, mutations: list[tuple], how: tuple | None, key_actor: str, pad: int
) -> None:
    core = replay_core
    payload = episode_payload(seed, mutations, how)
    if pad:  # an oversized payload: unknown field 99 of `pad` bytes keeps it parsable
        payload += b"\x9a\x06" + varint(pad) + b"\x00" * pad
    want = oracle_episode(payload, key_actor, core.cfg.max_payload_bytes)
    event(want or "accepted")
    before_digest = storage_digest(core)
    before_rejected = dict(core.rejected)
    before_inserted = core.storage.inserted_episodes  # type: ignore[union-attr]
    accepted = core.ingest(Keys("fuzz").episodes(key_actor), payload)
    if want is None:
        assert accepted, f"valid episode rejected: {dict(core.rejected)}"
        assert core.storage.inserted_episodes == before_inserted + 1  # type: ignore[union-attr]
        assert dict(core.rejected) == before_rejected
    else:
        assert not accepted
        diff = {r: n - before_rejected.get(r, 0) for r, n in core.rejected.items() if n != before_rejected.get(r, 0)}
        assert diff == {want: 1}
        assert storage_digest(core) == before_digest, "a rejected episode changed the stored data"
    assert np.isfinite(core.storage.records).all()  # type: ignore[union-attr]


request_bytes = st.one_of(
    st.binary(max_size=64),
    st.builds(
        lambda n, how: damaged(SampleRequest(batch_size=n).SerializeToString(), how), st.integers(0, 2**32 - 1), damage
    ),
    st.builds(lambda n: b"\x08" * n, st.sampled_from([MAX_REQUEST_BYTES, MAX_REQUEST_BYTES + 1, 10_000])),
    st.builds(lambda f, b: bytes([f]) + b, st.integers(0, 255), st.binary(max_size=16)),
)


@FUZZ
@given(payload=request_bytes)
def test_sample_requests_match_the_oracle(replay_core: ReplayStateMachine, payload: bytes) -> None:
    core = replay_core
    if len(payload) > MAX_REQUEST_BYTES:
        want: str | int = "oversized"
    else:
        try:
            size = SampleRequest.FromString(payload).batch_size
            want = size if 1 <= size <= core.cfg.max_batch_size else "bad_batch_size"
        except Exception:
            want = "unparsable"
    before = dict(core.rejected)
    try:
        got: str | int = core.parse_sample_request(payload).batch_size
    except RequestError as err:
        got = err.reason
        assert core.rejected[f"sample_{err.reason}"] == before.get(f"sample_{err.reason}", 0) + 1
    assert got == want


@FUZZ
@given(
    payload=st.one_of(
        st.binary(max_size=48),
        st.builds(
            lambda p, r, how: damaged(b"\x08" + varint(p) + (b"\x10\x01" if r else b""), how),
            st.integers(0, 2**64 - 1),
            st.booleans(),
            damage,
        ),
        st.just(b"\x08\x02" * 3000),
    )
)
def test_phase_requests_match_the_oracle(payload: bytes) -> None:
    core = ReplayStateMachine(
        ReplayConfig(run="fuzz-phase", env=ENV, capacity=4 * T, min_size_to_sample=0, rate_limit=False)
    )
    if len(payload) > MAX_REQUEST_BYTES:
        want: str | int = "oversized"
    else:
        try:
            phase = SetPhase.FromString(payload).phase
            want = phase if phase in (DENSE, SPARSE) else "bad_phase"
        except Exception:
            want = "unparsable"
    try:
        got: str | int = int(core.set_phase(payload).phase)
    except RequestError as err:
        got = err.reason
        assert core.phase == DENSE and core.phase_epoch == 0  # a refused request changes nothing
    assert got == want


# -- control at the learner ----------------------------------------------------------------


class FakeQuery:
    def __init__(self, payload: bytes) -> None:
        self.payload = _Payload(payload)
        self.replies: list[bytes] = []

    def reply(self, _key: str, payload: bytes) -> None:
        self.replies.append(payload)


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


@pytest.fixture(scope="module")
def control() -> Control:
    return Control(Keys("fuzz").control, LearnerConfig(run="fuzz", env=ENV))


@FUZZ
@given(
    payload=st.one_of(
        st.binary(max_size=64),
        st.builds(
            lambda c, how: damaged(ControlRequest(command=c).SerializeToString(), how),
            st.sampled_from(["switch", "status", "SWITCH", "jump", "", "switch\x00", "ü" * 40]),
            damage,
        ),
        st.just(b"\x0a\x80\x40" + b"x" * 8192),
    )
)
def test_control_requests_are_queued_or_refused_as_the_oracle_says(control: Control, payload: bytes) -> None:
    if len(payload) > MAX_CONTROL_BYTES:
        want = "oversized"
    else:
        try:
            ControlRequest.FromString(payload)
            want = "queued"
        except Exception:
            want = "unparsable"
    query = FakeQuery(payload)
    before = control.rejected
    control.on_query(query)  # type: ignore[arg-type]
    if want == "queued":
        assert not query.replies and control.rejected == before
        control._queue.get_nowait()
    else:
        reply = ControlReply.FromString(query.replies[0])
        assert not reply.ok and reply.message.startswith(want) and control.rejected == before + 1


# -- weights at the actors -------------------------------------------------------------------


def valid_weights(version: int = 9) -> PolicyWeights:
    torch_actor = Actor(SPEC.obs_dim, SPEC.goal_dim, SPEC.act_dim, (16, 16))
    w = PolicyWeights(run="fuzz", env_id=ENV, version=version, phase=DENSE)  # type: ignore[arg-type]
    actor_to_proto(torch_actor, w)
    for state, dim in ((w.observation_normalizer, SPEC.obs_dim), (w.goal_normalizer, SPEC.goal_dim)):
        codec.encode(np.zeros(dim, np.float32), state.mean)
        codec.encode(np.ones(dim, np.float32), state.std)
        state.clip = 5.0
    return w


VALID_WEIGHTS = valid_weights()

weights_mutation = st.one_of(
    st.tuples(st.just("hidden"), st.lists(st.integers(0, 2**32 - 1) | st.integers(0, 40), max_size=6)),
    st.tuples(st.just("tensor"), st.integers(0, 5), tensor_mutation),
    st.tuples(st.just("norm"), st.booleans(), tensor_mutation),
    st.tuples(st.just("std"), st.booleans(), st.sampled_from([0.0, -1.0, math.nan])),
    st.tuples(st.just("clip"), st.sampled_from([0.0, -5.0, math.nan, math.inf])),
    st.tuples(st.just("run"), st.sampled_from(["fuzz", "other", ""])),
    st.tuples(st.just("env"), st.sampled_from([ENV, "FetchPush-v4", "x"])),
    st.tuples(st.just("version"), st.sampled_from([0, 3, 4, 5, 2**64 - 1])),
    st.tuples(st.just("drop"), st.integers(0, 5)),
)


def weights_payload(mutations: list[tuple], how: tuple | None) -> bytes:
    w = PolicyWeights()
    w.CopyFrom(VALID_WEIGHTS)
    for m in mutations:
        if m[0] == "hidden":
            del w.hidden_sizes[:]
            w.hidden_sizes.extend(m[1])
        elif m[0] == "tensor":
            mutate_tensor(w.actor[m[1] % len(w.actor)].tensor, m[2])
        elif m[0] == "norm":
            state: NormalizerState = w.observation_normalizer if m[1] else w.goal_normalizer
            mutate_tensor(state.mean, m[2])
        elif m[0] == "std":
            std = np.ones(SPEC.obs_dim, np.float32)
            std[0] = m[2]
            codec.encode(std, w.observation_normalizer.std)
        elif m[0] == "clip":
            w.goal_normalizer.clip = m[1]
        elif m[0] == "run":
            w.run = m[1]
        elif m[0] == "env":
            w.env_id = m[1]
        elif m[0] == "version":
            w.version = m[1]
        elif m[0] == "drop" and len(w.actor) > 1:
            del w.actor[m[1] % len(w.actor)]
    return damaged(w.SerializeToString(), how)


@FUZZ
@given(mutations=st.lists(weights_mutation, max_size=3), how=damage)
def test_weights_are_loaded_only_when_whole_and_never_raise_anything_else(mutations: list[tuple], how: Any) -> None:
    payload = weights_payload(mutations, how)
    try:
        loaded = load_weights(payload, run="fuzz", spec=SPEC, current_version=4)
    except WeightsError as err:
        assert err.reason  # a counter key for the worker's ActorStatus.rejected
        return
    w = PolicyWeights.FromString(payload)  # accepted: it must be a whole, consistent message
    assert w.run == "fuzz" and w.env_id == ENV and w.version > 4
    import torch

    assert all(torch.isfinite(p).all() for p in loaded.actor.parameters())
    assert np.isfinite(loaded.obs_norm.mean).all() and (loaded.obs_norm.std > 0).all() and loaded.obs_norm.clip > 0
    out = loaded.actor(torch.zeros(1, SPEC.obs_dim), torch.zeros(1, SPEC.goal_dim))
    assert out.shape == (1, SPEC.act_dim)


def test_tiny_weights_asking_for_huge_layers_are_refused_without_allocating() -> None:
    """28 bytes asking for two 65536-wide layers used to allocate 16 GB (fixed in the actor)."""
    w = PolicyWeights(run="fuzz", env_id=ENV, version=9, hidden_sizes=[65536, 65536])
    with pytest.raises(WeightsError) as err:
        load_weights(w.SerializeToString(), run="fuzz", spec=SPEC, current_version=0)
    assert err.value.reason == "bad_shape"


# -- sample batches at the learner --------------------------------------------------------------

B = 8


def valid_batch() -> SampleBatch:
    rng = np.random.default_rng(0)
    batch = SampleBatch(phase=DENSE, phase_epoch=0, inserted_episodes=3)  # type: ignore[arg-type]
    for name, shape in (
        ("observation", (B, SPEC.obs_dim)),
        ("action", (B, SPEC.act_dim)),
        ("reward", (B,)),
        ("next_observation", (B, SPEC.obs_dim)),
        ("goal", (B, SPEC.goal_dim)),
        ("next_achieved_goal", (B, SPEC.goal_dim)),
    ):
        codec.encode(rng.normal(size=shape).astype(np.float32), getattr(batch, name))
    codec.encode(np.zeros(B, bool), batch.relabeled)
    return batch


BATCH_FIELDS = ["observation", "action", "reward", "next_observation", "goal"]


@FUZZ
@given(mutations=st.lists(st.tuples(st.sampled_from(BATCH_FIELDS), tensor_mutation), max_size=2), how=damage)
def test_sample_batches_decode_or_raise_codec_error(mutations: list[tuple], how: Any) -> None:
    batch = valid_batch()
    for name, mutation in mutations:
        mutate_tensor(getattr(batch, name), mutation)
    payload = damaged(batch.SerializeToString(), how)
    try:
        raw = decode_batch(payload, SPEC, B)
    except codec.CodecError:
        return
    for arr, dim in ((raw.obs, SPEC.obs_dim), (raw.next_obs, SPEC.obs_dim), (raw.goal, SPEC.goal_dim)):
        assert arr.shape == (B, dim) and np.isfinite(arr).all()
    assert raw.reward.shape == (B,) and raw.action.shape == (B, SPEC.act_dim)


# -- the shared codec, shape-free decoding (used by `d2sr inspect` on MCAP files) ----------------


def test_shape_free_decode_of_huge_dims_raises_codec_error() -> None:
    tensor = Tensor(dtype=1, shape=[2**32, 2**32], data=b"")  # 2**64 elements wrap to 0 in int64
    with pytest.raises(codec.CodecError):
        codec.decode(tensor, "is_success", dtype=np.float32)
