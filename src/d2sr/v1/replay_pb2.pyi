from d2sr.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SampleRequest(_message.Message):
    __slots__ = ("batch_size", "ratio_updates", "learner_start")
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    RATIO_UPDATES_FIELD_NUMBER: _ClassVar[int]
    LEARNER_START_FIELD_NUMBER: _ClassVar[int]
    batch_size: int
    ratio_updates: int
    learner_start: int
    def __init__(self, batch_size: _Optional[int] = ..., ratio_updates: _Optional[int] = ..., learner_start: _Optional[int] = ...) -> None: ...

class SampleBatch(_message.Message):
    __slots__ = ("observation", "action", "reward", "next_observation", "goal", "next_achieved_goal", "relabeled", "phase", "phase_epoch", "inserted_episodes", "inserted_transitions", "reward_phase", "quality", "warmup", "warmup_grant")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    NEXT_ACHIEVED_GOAL_FIELD_NUMBER: _ClassVar[int]
    RELABELED_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    PHASE_EPOCH_FIELD_NUMBER: _ClassVar[int]
    INSERTED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    INSERTED_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    REWARD_PHASE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    WARMUP_FIELD_NUMBER: _ClassVar[int]
    WARMUP_GRANT_FIELD_NUMBER: _ClassVar[int]
    observation: _tensor_pb2.Tensor
    action: _tensor_pb2.Tensor
    reward: _tensor_pb2.Tensor
    next_observation: _tensor_pb2.Tensor
    goal: _tensor_pb2.Tensor
    next_achieved_goal: _tensor_pb2.Tensor
    relabeled: _tensor_pb2.Tensor
    phase: _tensor_pb2.RewardPhase
    phase_epoch: int
    inserted_episodes: int
    inserted_transitions: int
    reward_phase: _tensor_pb2.Tensor
    quality: _containers.RepeatedCompositeFieldContainer[PhaseQuality]
    warmup: bool
    warmup_grant: int
    def __init__(self, observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., action: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., reward: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., next_observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., goal: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., next_achieved_goal: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., relabeled: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., phase_epoch: _Optional[int] = ..., inserted_episodes: _Optional[int] = ..., inserted_transitions: _Optional[int] = ..., reward_phase: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., quality: _Optional[_Iterable[_Union[PhaseQuality, _Mapping]]] = ..., warmup: _Optional[bool] = ..., warmup_grant: _Optional[int] = ...) -> None: ...

class SetPhase(_message.Message):
    __slots__ = ("phase", "recompute")
    PHASE_FIELD_NUMBER: _ClassVar[int]
    RECOMPUTE_FIELD_NUMBER: _ClassVar[int]
    phase: _tensor_pb2.RewardPhase
    recompute: bool
    def __init__(self, phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., recompute: _Optional[bool] = ...) -> None: ...

class Warmup(_message.Message):
    __slots__ = ("updates", "grant")
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    GRANT_FIELD_NUMBER: _ClassVar[int]
    updates: int
    grant: int
    def __init__(self, updates: _Optional[int] = ..., grant: _Optional[int] = ...) -> None: ...

class PhaseQuality(_message.Message):
    __slots__ = ("phase", "episodes", "moved", "reached")
    PHASE_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    MOVED_FIELD_NUMBER: _ClassVar[int]
    REACHED_FIELD_NUMBER: _ClassVar[int]
    phase: _tensor_pb2.RewardPhase
    episodes: int
    moved: int
    reached: int
    def __init__(self, phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., episodes: _Optional[int] = ..., moved: _Optional[int] = ..., reached: _Optional[int] = ...) -> None: ...

class ReplayStats(_message.Message):
    __slots__ = ("episodes", "transitions", "inserted_episodes", "sampled_transitions", "rejected", "phase", "phase_epoch", "dense_reward", "method", "capacity_transitions", "evicted_episodes", "bytes_per_transition", "sample_waits", "sample_wait_s", "insert_pauses", "samples_per_insert", "min_size_to_sample", "env_id", "inserted_transitions", "sample_requests", "inserts_paused", "uptime_s", "actors", "updates_per_episode", "sampled_batches", "quality", "warmup_batches", "warmup_left", "ratio_batches")
    class RejectedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class ActorsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: ActorCounts
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[ActorCounts, _Mapping]] = ...) -> None: ...
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    INSERTED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    PHASE_EPOCH_FIELD_NUMBER: _ClassVar[int]
    DENSE_REWARD_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    CAPACITY_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    EVICTED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    BYTES_PER_TRANSITION_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_WAITS_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_WAIT_S_FIELD_NUMBER: _ClassVar[int]
    INSERT_PAUSES_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_INSERT_FIELD_NUMBER: _ClassVar[int]
    MIN_SIZE_TO_SAMPLE_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    INSERTED_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    INSERTS_PAUSED_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    ACTORS_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_EPISODE_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    WARMUP_BATCHES_FIELD_NUMBER: _ClassVar[int]
    WARMUP_LEFT_FIELD_NUMBER: _ClassVar[int]
    RATIO_BATCHES_FIELD_NUMBER: _ClassVar[int]
    episodes: int
    transitions: int
    inserted_episodes: int
    sampled_transitions: int
    rejected: _containers.ScalarMap[str, int]
    phase: _tensor_pb2.RewardPhase
    phase_epoch: int
    dense_reward: str
    method: str
    capacity_transitions: int
    evicted_episodes: int
    bytes_per_transition: float
    sample_waits: int
    sample_wait_s: float
    insert_pauses: int
    samples_per_insert: float
    min_size_to_sample: int
    env_id: str
    inserted_transitions: int
    sample_requests: int
    inserts_paused: bool
    uptime_s: float
    actors: _containers.MessageMap[str, ActorCounts]
    updates_per_episode: float
    sampled_batches: int
    quality: _containers.RepeatedCompositeFieldContainer[PhaseQuality]
    warmup_batches: int
    warmup_left: int
    ratio_batches: int
    def __init__(self, episodes: _Optional[int] = ..., transitions: _Optional[int] = ..., inserted_episodes: _Optional[int] = ..., sampled_transitions: _Optional[int] = ..., rejected: _Optional[_Mapping[str, int]] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., phase_epoch: _Optional[int] = ..., dense_reward: _Optional[str] = ..., method: _Optional[str] = ..., capacity_transitions: _Optional[int] = ..., evicted_episodes: _Optional[int] = ..., bytes_per_transition: _Optional[float] = ..., sample_waits: _Optional[int] = ..., sample_wait_s: _Optional[float] = ..., insert_pauses: _Optional[int] = ..., samples_per_insert: _Optional[float] = ..., min_size_to_sample: _Optional[int] = ..., env_id: _Optional[str] = ..., inserted_transitions: _Optional[int] = ..., sample_requests: _Optional[int] = ..., inserts_paused: _Optional[bool] = ..., uptime_s: _Optional[float] = ..., actors: _Optional[_Mapping[str, ActorCounts]] = ..., updates_per_episode: _Optional[float] = ..., sampled_batches: _Optional[int] = ..., quality: _Optional[_Iterable[_Union[PhaseQuality, _Mapping]]] = ..., warmup_batches: _Optional[int] = ..., warmup_left: _Optional[int] = ..., ratio_batches: _Optional[int] = ...) -> None: ...

class ActorCounts(_message.Message):
    __slots__ = ("episodes", "gaps", "restarts", "next_index", "out_of_order", "sequence_restarts")
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    GAPS_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    NEXT_INDEX_FIELD_NUMBER: _ClassVar[int]
    OUT_OF_ORDER_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_RESTARTS_FIELD_NUMBER: _ClassVar[int]
    episodes: int
    gaps: int
    restarts: int
    next_index: int
    out_of_order: int
    sequence_restarts: int
    def __init__(self, episodes: _Optional[int] = ..., gaps: _Optional[int] = ..., restarts: _Optional[int] = ..., next_index: _Optional[int] = ..., out_of_order: _Optional[int] = ..., sequence_restarts: _Optional[int] = ...) -> None: ...

class FlowControl(_message.Message):
    __slots__ = ("pause", "inserted_transitions", "sampled_transitions", "samples_per_insert", "updates_per_episode", "inserted_episodes", "sampled_batches")
    PAUSE_FIELD_NUMBER: _ClassVar[int]
    INSERTED_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_INSERT_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_EPISODE_FIELD_NUMBER: _ClassVar[int]
    INSERTED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    pause: bool
    inserted_transitions: int
    sampled_transitions: int
    samples_per_insert: float
    updates_per_episode: float
    inserted_episodes: int
    sampled_batches: int
    def __init__(self, pause: _Optional[bool] = ..., inserted_transitions: _Optional[int] = ..., sampled_transitions: _Optional[int] = ..., samples_per_insert: _Optional[float] = ..., updates_per_episode: _Optional[float] = ..., inserted_episodes: _Optional[int] = ..., sampled_batches: _Optional[int] = ...) -> None: ...
