from d2sr.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class NormalizerState(_message.Message):
    __slots__ = ("mean", "std", "count", "clip")
    MEAN_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    CLIP_FIELD_NUMBER: _ClassVar[int]
    mean: _tensor_pb2.Tensor
    std: _tensor_pb2.Tensor
    count: int
    clip: float
    def __init__(self, mean: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., std: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., count: _Optional[int] = ..., clip: _Optional[float] = ...) -> None: ...

class PolicyWeights(_message.Message):
    __slots__ = ("run", "env_id", "version", "phase", "updates", "hidden_sizes", "actor", "observation_normalizer", "goal_normalizer", "resets", "published_unix_s")
    RUN_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    HIDDEN_SIZES_FIELD_NUMBER: _ClassVar[int]
    ACTOR_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_NORMALIZER_FIELD_NUMBER: _ClassVar[int]
    GOAL_NORMALIZER_FIELD_NUMBER: _ClassVar[int]
    RESETS_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_UNIX_S_FIELD_NUMBER: _ClassVar[int]
    run: str
    env_id: str
    version: int
    phase: _tensor_pb2.RewardPhase
    updates: int
    hidden_sizes: _containers.RepeatedScalarFieldContainer[int]
    actor: _containers.RepeatedCompositeFieldContainer[_tensor_pb2.NamedTensor]
    observation_normalizer: NormalizerState
    goal_normalizer: NormalizerState
    resets: int
    published_unix_s: float
    def __init__(self, run: _Optional[str] = ..., env_id: _Optional[str] = ..., version: _Optional[int] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., updates: _Optional[int] = ..., hidden_sizes: _Optional[_Iterable[int]] = ..., actor: _Optional[_Iterable[_Union[_tensor_pb2.NamedTensor, _Mapping]]] = ..., observation_normalizer: _Optional[_Union[NormalizerState, _Mapping]] = ..., goal_normalizer: _Optional[_Union[NormalizerState, _Mapping]] = ..., resets: _Optional[int] = ..., published_unix_s: _Optional[float] = ...) -> None: ...

class ControlRequest(_message.Message):
    __slots__ = ("command",)
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    command: str
    def __init__(self, command: _Optional[str] = ...) -> None: ...

class ControlReply(_message.Message):
    __slots__ = ("ok", "message", "phase", "env_steps", "updates", "reset_done", "epoch", "test_success", "weights_version", "method", "env_id", "switched", "service_restarts", "last_epoch")
    OK_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    RESET_DONE_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    TEST_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    SWITCHED_FIELD_NUMBER: _ClassVar[int]
    SERVICE_RESTARTS_FIELD_NUMBER: _ClassVar[int]
    LAST_EPOCH_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    message: str
    phase: _tensor_pb2.RewardPhase
    env_steps: int
    updates: int
    reset_done: bool
    epoch: int
    test_success: float
    weights_version: int
    method: str
    env_id: str
    switched: bool
    service_restarts: int
    last_epoch: LearnerMetrics
    def __init__(self, ok: _Optional[bool] = ..., message: _Optional[str] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., env_steps: _Optional[int] = ..., updates: _Optional[int] = ..., reset_done: _Optional[bool] = ..., epoch: _Optional[int] = ..., test_success: _Optional[float] = ..., weights_version: _Optional[int] = ..., method: _Optional[str] = ..., env_id: _Optional[str] = ..., switched: _Optional[bool] = ..., service_restarts: _Optional[int] = ..., last_epoch: _Optional[_Union[LearnerMetrics, _Mapping]] = ...) -> None: ...

class EvalRequest(_message.Message):
    __slots__ = ("request_id", "weights_version", "episodes", "epoch")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    weights_version: int
    episodes: int
    epoch: int
    def __init__(self, request_id: _Optional[int] = ..., weights_version: _Optional[int] = ..., episodes: _Optional[int] = ..., epoch: _Optional[int] = ...) -> None: ...

class EvalResult(_message.Message):
    __slots__ = ("weights_version", "episodes", "success_rate", "mean_final_distance", "actor_id", "request_id", "epoch", "phase")
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_RATE_FIELD_NUMBER: _ClassVar[int]
    MEAN_FINAL_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    ACTOR_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    weights_version: int
    episodes: int
    success_rate: float
    mean_final_distance: float
    actor_id: str
    request_id: int
    epoch: int
    phase: _tensor_pb2.RewardPhase
    def __init__(self, weights_version: _Optional[int] = ..., episodes: _Optional[int] = ..., success_rate: _Optional[float] = ..., mean_final_distance: _Optional[float] = ..., actor_id: _Optional[str] = ..., request_id: _Optional[int] = ..., epoch: _Optional[int] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ...) -> None: ...

class LearnerMetrics(_message.Message):
    __slots__ = ("epoch", "env_steps", "episodes", "updates", "test_success", "critic_loss", "actor_loss", "mean_q", "phase", "wait_share", "wall_time_s", "weights_version", "updates_per_s", "switched", "method", "run", "test_final_distance", "resets", "trigger", "updates_per_episode", "moved_episodes", "reached_episodes", "epoch_moved", "epoch_reached", "warmup_updates", "service_restarts")
    EPOCH_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    TEST_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    CRITIC_LOSS_FIELD_NUMBER: _ClassVar[int]
    ACTOR_LOSS_FIELD_NUMBER: _ClassVar[int]
    MEAN_Q_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    WAIT_SHARE_FIELD_NUMBER: _ClassVar[int]
    WALL_TIME_S_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_S_FIELD_NUMBER: _ClassVar[int]
    SWITCHED_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    RUN_FIELD_NUMBER: _ClassVar[int]
    TEST_FINAL_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    RESETS_FIELD_NUMBER: _ClassVar[int]
    TRIGGER_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_EPISODE_FIELD_NUMBER: _ClassVar[int]
    MOVED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    REACHED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPOCH_MOVED_FIELD_NUMBER: _ClassVar[int]
    EPOCH_REACHED_FIELD_NUMBER: _ClassVar[int]
    WARMUP_UPDATES_FIELD_NUMBER: _ClassVar[int]
    SERVICE_RESTARTS_FIELD_NUMBER: _ClassVar[int]
    epoch: int
    env_steps: int
    episodes: int
    updates: int
    test_success: float
    critic_loss: float
    actor_loss: float
    mean_q: float
    phase: _tensor_pb2.RewardPhase
    wait_share: float
    wall_time_s: float
    weights_version: int
    updates_per_s: float
    switched: bool
    method: str
    run: str
    test_final_distance: float
    resets: int
    trigger: str
    updates_per_episode: float
    moved_episodes: int
    reached_episodes: int
    epoch_moved: int
    epoch_reached: int
    warmup_updates: int
    service_restarts: int
    def __init__(self, epoch: _Optional[int] = ..., env_steps: _Optional[int] = ..., episodes: _Optional[int] = ..., updates: _Optional[int] = ..., test_success: _Optional[float] = ..., critic_loss: _Optional[float] = ..., actor_loss: _Optional[float] = ..., mean_q: _Optional[float] = ..., phase: _Optional[_Union[_tensor_pb2.RewardPhase, str]] = ..., wait_share: _Optional[float] = ..., wall_time_s: _Optional[float] = ..., weights_version: _Optional[int] = ..., updates_per_s: _Optional[float] = ..., switched: _Optional[bool] = ..., method: _Optional[str] = ..., run: _Optional[str] = ..., test_final_distance: _Optional[float] = ..., resets: _Optional[int] = ..., trigger: _Optional[str] = ..., updates_per_episode: _Optional[float] = ..., moved_episodes: _Optional[int] = ..., reached_episodes: _Optional[int] = ..., epoch_moved: _Optional[int] = ..., epoch_reached: _Optional[int] = ..., warmup_updates: _Optional[int] = ..., service_restarts: _Optional[int] = ...) -> None: ...

class ActorStatus(_message.Message):
    __slots__ = ("actor_id", "env_id", "episodes", "env_steps", "steps_per_s", "weights_version", "restarts", "paused", "rejected", "pid")
    class RejectedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    ACTOR_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    STEPS_PER_S_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_VERSION_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    PAUSED_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    actor_id: str
    env_id: str
    episodes: int
    env_steps: int
    steps_per_s: float
    weights_version: int
    restarts: int
    paused: bool
    rejected: _containers.ScalarMap[str, int]
    pid: int
    def __init__(self, actor_id: _Optional[str] = ..., env_id: _Optional[str] = ..., episodes: _Optional[int] = ..., env_steps: _Optional[int] = ..., steps_per_s: _Optional[float] = ..., weights_version: _Optional[int] = ..., restarts: _Optional[int] = ..., paused: _Optional[bool] = ..., rejected: _Optional[_Mapping[str, int]] = ..., pid: _Optional[int] = ...) -> None: ...
