from d2sr.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Episode(_message.Message):
    __slots__ = ("env_id", "actor_id", "episode_index", "weights_version", "phase", "observation", "achieved_goal", "desired_goal", "action", "is_success", "collected_unix_s", "seed", "stored_phase", "restarts")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    ACTOR_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_INDEX_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACHIEVED_GOAL_FIELD_NUMBER: _ClassVar[int]
    DESIRED_GOAL_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    IS_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    COLLECTED_UNIX_S_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STORED_PHASE_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    env_id: str
    actor_id: str
    episode_index: int
    weights_version: int
    phase: _tensor_pb2.RewardPhase
    observation: _tensor_pb2.Tensor
    achieved_goal: _tensor_pb2.Tensor
    desired_goal: _tensor_pb2.Tensor
    action: _tensor_pb2.Tensor
    is_success: _tensor_pb2.Tensor
    collected_unix_s: float
    seed: int
    stored_phase: _tensor_pb2.RewardPhase
    restarts: int
    def __init__(self, env_id: _Optional[str] = ..., actor_id: _Optional[str] = ..., episode_index: _Optional[int] = ..., weights_version: _Optional[int] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., achieved_goal: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., desired_goal: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., action: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., is_success: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., collected_unix_s: _Optional[float] = ..., seed: _Optional[int] = ..., stored_phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., restarts: _Optional[int] = ...) -> None: ...
