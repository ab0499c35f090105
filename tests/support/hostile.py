"""Hostile input: one payload of every bad-input class, byte-level damage, structured tensor
mutations and protobuf varints (the fuzzers' building blocks; their oracle is in oracles.py)."""

from __future__ import annotations

import numpy as np

from d2sr.core import codec
from d2sr.v1.tensor_pb2 import DType, Tensor
from support.data import make_episode, random_arrays


def bad_inputs() -> list[tuple[str, str, bytes]]:
    """(expected reason, actor id of the key, payload) for every bad-input class."""
    rng = np.random.default_rng(9)
    good = random_arrays(rng)
    out: list[tuple[str, str, bytes]] = [("unparsable", "a-0", b"\x0a\xff\xff\xff\x01garbage")]
    wrong_shape = dict(good, observation=good["observation"][:, :10].copy())
    out.append(("bad_shape", "a-0", make_episode(wrong_shape).SerializeToString()))
    wrong_dtype = dict(good, action=good["action"].astype(np.float64))
    out.append(("bad_dtype", "a-0", make_episode(wrong_dtype).SerializeToString()))
    nan = {k: v.copy() for k, v in good.items()}
    nan["achieved_goal"][3, 1] = np.nan
    out.append(("non_finite", "a-0", make_episode(nan).SerializeToString()))
    inf = {k: v.copy() for k, v in good.items()}
    inf["desired_goal"][0, 0] = np.inf
    out.append(("non_finite", "a-0", make_episode(inf).SerializeToString()))
    short = make_episode(good)
    short.observation.data = short.observation.data[:-4]
    out.append(("bad_size", "a-0", short.SerializeToString()))
    out.append(("unknown_env", "a-0", make_episode(good, env_id="CartPole-v1").SerializeToString()))
    out.append(
        (
            "wrong_env",
            "a-0",
            make_episode(random_arrays(rng, "FetchReach-v4"), env_id="FetchReach-v4").SerializeToString(),
        )
    )
    out.append(("actor_mismatch", "a-1", make_episode(good, actor_id="a-0").SerializeToString()))
    out.append(("oversized", "a-0", b"\x00" * 300_000))
    bad_success = dict(good, is_success=np.full(50, 0.5, np.float32))
    out.append(("bad_value", "a-0", make_episode(bad_success).SerializeToString()))
    unspecified = make_episode(good)
    unspecified.action.dtype = DType.DTYPE_UNSPECIFIED
    out.append(("bad_dtype", "a-0", unspecified.SerializeToString()))
    return out


# -- hostile input: damage, mutations and the replay's contract as an oracle --------------


def damaged(payload: bytes, how: tuple | None) -> bytes:
    """Byte-level damage: ("truncate", at), ("flip", at, xor) or ("insert", at, bytes); at in [0, 1]."""
    if how is None or not payload:
        return payload
    at = min(int(how[1] * len(payload)), len(payload) - 1)
    if how[0] == "truncate":
        return payload[:at]
    if how[0] == "flip":
        return payload[:at] + bytes([payload[at] ^ how[2]]) + payload[at + 1 :]
    return payload[:at] + how[2] + payload[at:]


def mutate_tensor(tensor: Tensor, mutation: tuple) -> None:
    """A structured mutation of a Tensor in place: dtype, shape, data cut / added, one value, float64."""
    kind = mutation[0]
    if kind == "dtype":
        tensor.dtype = mutation[1] if 0 <= mutation[1] <= 6 else tensor.dtype  # proto3 enums are open, but
        if not 0 <= mutation[1] <= 6:  # the Python setter refuses unknown values: go through bytes
            raw = tensor.SerializeToString() + bytes([0x08]) + varint(mutation[1] & (2**64 - 1))
            tensor.ParseFromString(raw)
    elif kind == "shape":
        del tensor.shape[:]
        tensor.shape.extend(mutation[1])
    elif kind == "data_cut":
        tensor.data = tensor.data[: max(0, len(tensor.data) - mutation[1])]
    elif kind == "data_add":
        tensor.data = tensor.data + mutation[1]
    elif kind == "value":
        arr = np.frombuffer(tensor.data, np.float32).copy() if len(tensor.data) % 4 == 0 else None
        if arr is not None and arr.size:
            arr[mutation[1] % arr.size] = mutation[2]
            tensor.data = arr.tobytes()
    elif kind == "as_float64" and tensor.dtype == 1 and len(tensor.data) % 4 == 0:
        codec.encode(np.frombuffer(tensor.data, np.float32).astype(np.float64).reshape(-1), tensor)


def varint(value: int) -> bytes:
    """Protobuf's base-128 varint encoding of a non-negative int."""
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)
