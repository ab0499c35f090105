"""The wire contract: .proto files compile with stock protoc, the checked-in Python is
current, and docs/design.md §7's names, numbers and types hold."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest
from google.protobuf.descriptor import FieldDescriptor as F
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet
from google.protobuf.message import Message

from d2sr.v1 import episode_pb2, learner_pb2, replay_pb2, tensor_pb2

ROOT = Path(__file__).resolve().parent.parent
PROTOS = sorted((ROOT / "proto" / "d2sr" / "v1").glob("*.proto"))
MODULES = {"tensor": tensor_pb2, "episode": episode_pb2, "replay": replay_pb2, "learner": learner_pb2}


def test_checked_in_code_matches_the_proto_sources(tmp_path: Path) -> None:
    """Fails when a .proto changed without `make proto`."""
    out = tmp_path / "set.pb"
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{ROOT / 'proto'}", f"--descriptor_set_out={out}",
         *(str(p.relative_to(ROOT / "proto")) for p in PROTOS)],
        check=True,
    )  # fmt: skip
    compiled = {f.name: f for f in FileDescriptorSet.FromString(out.read_bytes()).file}
    assert set(compiled) == {f"d2sr/v1/{p.name}" for p in PROTOS}
    for name, proto in compiled.items():
        checked_in = FileDescriptorProto.FromString(MODULES[Path(name).stem].DESCRIPTOR.serialized_pb)
        assert without_json_names(checked_in) == without_json_names(proto), f"{name} is stale: run `make proto`"


def without_json_names(file: FileDescriptorProto) -> FileDescriptorProto:
    """protoc fills json_name in descriptor sets but not in Python gencode; it is derived."""
    file = FileDescriptorProto.FromString(file.SerializeToString())
    stack = list(file.message_type)
    while stack:
        message = stack.pop()
        for f in message.field:
            f.ClearField("json_name")
        stack.extend(message.nested_type)
    return file


def test_generated_code_says_do_not_edit() -> None:
    for module in MODULES.values():
        assert "DO NOT EDIT" in Path(importlib.import_module(module.__name__).__file__).read_text()


def fields(message: type[Message]) -> dict[str, tuple[int, int, bool]]:
    return {
        f.name: (f.number, f.type, f.label == F.LABEL_REPEATED if hasattr(f, "label") else f.is_repeated)
        for f in message.DESCRIPTOR.fields
    }


T, U64, U32, STR, BOOL, ENUM, MSG, I64, BYTES = (
    F.TYPE_MESSAGE, F.TYPE_UINT64, F.TYPE_UINT32, F.TYPE_STRING, F.TYPE_BOOL, F.TYPE_ENUM, F.TYPE_MESSAGE,
    F.TYPE_INT64, F.TYPE_BYTES,
)  # fmt: skip

CONTRACT = {
    tensor_pb2.Tensor: {"dtype": (1, ENUM, False), "shape": (2, I64, True), "data": (3, BYTES, False)},
    episode_pb2.Episode: {
        "env_id": (1, STR, False), "actor_id": (2, STR, False), "episode_index": (3, U64, False),
        "weights_version": (4, U64, False), "phase": (5, ENUM, False), "observation": (6, T, False),
        "achieved_goal": (7, T, False), "desired_goal": (8, T, False), "action": (9, T, False),
        "is_success": (10, T, False), "restarts": (14, U64, False),
    },
    replay_pb2.SampleRequest: {"batch_size": (1, U32, False)},
    replay_pb2.SampleBatch: {
        "observation": (1, T, False), "action": (2, T, False), "reward": (3, T, False),
        "next_observation": (4, T, False), "goal": (5, T, False), "next_achieved_goal": (6, T, False),
        "relabeled": (7, T, False), "phase": (8, ENUM, False), "phase_epoch": (9, U64, False),
    },
    replay_pb2.SetPhase: {"phase": (1, ENUM, False), "recompute": (2, BOOL, False)},
    replay_pb2.ReplayStats: {
        "episodes": (1, U64, False), "transitions": (2, U64, False), "inserted_episodes": (3, U64, False),
        "sampled_transitions": (4, U64, False), "rejected": (5, MSG, True), "phase": (6, ENUM, False),
        "phase_epoch": (7, U64, False), "dense_reward": (8, STR, False), "method": (9, STR, False),
        "actors": (23, MSG, True),
    },
    replay_pb2.ActorCounts: {
        "episodes": (1, U64, False), "gaps": (2, U64, False), "restarts": (3, U64, False),
        "next_index": (4, U64, False), "out_of_order": (5, U64, False), "sequence_restarts": (6, U64, False),
    },
    learner_pb2.ControlRequest: {"command": (1, STR, False)},
    learner_pb2.ControlReply: {
        "ok": (1, BOOL, False), "message": (2, STR, False), "phase": (3, ENUM, False),
        "env_steps": (4, U64, False), "updates": (5, U64, False), "reset_done": (6, BOOL, False),
    },
}  # fmt: skip


@pytest.mark.parametrize("message", list(CONTRACT), ids=lambda m: m.DESCRIPTOR.name)
def test_design_contract_fields(message: type[Message]) -> None:
    have = fields(message)
    for name, spec in CONTRACT[message].items():
        assert have.get(name) == spec, f"{message.DESCRIPTOR.name}.{name}: {have.get(name)} != {spec}"
    assert message.DESCRIPTOR.file.package == "d2sr.v1"


def test_enums_and_rejected_map() -> None:
    assert dict(tensor_pb2.DType.items()) == {
        "DTYPE_UNSPECIFIED": 0, "DTYPE_FLOAT32": 1, "DTYPE_FLOAT64": 2, "DTYPE_INT32": 3,
        "DTYPE_INT64": 4, "DTYPE_UINT8": 5, "DTYPE_BOOL": 6,
    }  # fmt: skip
    assert dict(tensor_pb2.RewardPhase.items()) == {
        "REWARD_PHASE_UNSPECIFIED": 0, "REWARD_PHASE_DENSE": 1, "REWARD_PHASE_SPARSE": 2,
    }  # fmt: skip
    entry = replay_pb2.ReplayStats.DESCRIPTOR.fields_by_name["rejected"].message_type
    assert entry.GetOptions().map_entry
    assert (entry.fields_by_name["key"].type, entry.fields_by_name["value"].type) == (STR, U64)
    actors = replay_pb2.ReplayStats.DESCRIPTOR.fields_by_name["actors"].message_type
    assert actors.GetOptions().map_entry and actors.fields_by_name["key"].type == STR
    assert actors.fields_by_name["value"].message_type is replay_pb2.ActorCounts.DESCRIPTOR


def test_every_message_states_its_next_id() -> None:
    for proto in PROTOS:
        text = proto.read_text()
        assert text.count("// Next ID:") >= text.count("\nmessage ") + text.count("\nenum "), proto.name
