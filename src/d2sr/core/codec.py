"""numpy <-> d2sr.v1.Tensor, and strict decoding of whole messages.

Encoding writes little-endian C-order bytes. Decoding is zero-copy (np.frombuffer over the
message's bytes, so the result is read-only) and every problem raises CodecError naming the
field, so a service can reject and count a bad payload without touching its state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from google.protobuf.message import DecodeError, Message

from d2sr.v1.tensor_pb2 import DType, Tensor

M = TypeVar("M", bound=Message)

_TO_NUMPY: dict[int, np.dtype] = {
    DType.DTYPE_FLOAT32: np.dtype("<f4"),
    DType.DTYPE_FLOAT64: np.dtype("<f8"),
    DType.DTYPE_INT32: np.dtype("<i4"),
    DType.DTYPE_INT64: np.dtype("<i8"),
    DType.DTYPE_UINT8: np.dtype("u1"),
    DType.DTYPE_BOOL: np.dtype("?"),
}
_FROM_NUMPY: dict[str, int] = {dt.str.lstrip("<>|="): code for code, dt in _TO_NUMPY.items()}


class CodecError(ValueError):
    """A payload or tensor that does not match the contract. `reason` is a short counter key."""

    def __init__(self, field: str, problem: str, reason: str = "bad_tensor") -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.reason = reason


def encode(array: np.ndarray | Sequence[float], out: Tensor | None = None) -> Tensor:
    """A Tensor holding `array` (converted to little-endian C order). Fills `out` if given."""
    arr = np.asarray(array)
    key = arr.dtype.str.lstrip("<>|=")
    if key not in _FROM_NUMPY:
        raise TypeError(f"dtype {arr.dtype} has no DType; use one of {sorted(_FROM_NUMPY)}")
    dtype = _FROM_NUMPY[key]
    arr = arr.astype(_TO_NUMPY[dtype], order="C", copy=False)  # keeps 0-d arrays 0-d
    tensor = Tensor() if out is None else out
    tensor.dtype = dtype  # type: ignore[assignment]
    del tensor.shape[:]
    tensor.shape.extend(arr.shape)
    tensor.data = arr.tobytes()
    return tensor


def decode(
    tensor: Tensor,
    field: str,
    *,
    dtype: np.dtype | type | str | None = None,
    shape: Sequence[int | None] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """The array of `tensor`, checked. `shape` entries of None match any size.

    Raises CodecError naming `field` for an unknown or unexpected dtype, a negative or
    mismatched shape, data of the wrong size, or (with finite=True) NaN/inf values.
    """
    if tensor.dtype not in _TO_NUMPY:
        raise CodecError(field, f"unknown or unspecified dtype {tensor.dtype}", "bad_dtype")
    np_dtype = _TO_NUMPY[tensor.dtype]
    if dtype is not None and np.dtype(dtype).newbyteorder("<") != np_dtype.newbyteorder("<"):
        raise CodecError(field, f"dtype {np_dtype.name}, expected {np.dtype(dtype).name}", "bad_dtype")
    dims = tuple(tensor.shape)
    if any(d < 0 for d in dims):
        raise CodecError(field, f"negative dimension in shape {list(dims)}", "bad_shape")
    if shape is not None and (
        len(dims) != len(shape) or any(s is not None and s != d for s, d in zip(shape, dims, strict=True))
    ):
        want = ", ".join("*" if s is None else str(s) for s in shape)
        raise CodecError(field, f"shape {list(dims)}, expected [{want}]", "bad_shape")
    count = math.prod(dims)  # Python ints: huge dims must not wrap around as int64 would
    expected = count * np_dtype.itemsize
    if len(tensor.data) != expected:
        raise CodecError(
            field, f"{len(tensor.data)} data bytes for shape {list(dims)} of {np_dtype.name} ({expected})", "bad_size"
        )
    arr = np.frombuffer(tensor.data, dtype=np_dtype, count=count).reshape(dims)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise CodecError(field, "contains NaN or inf", "non_finite")
    return arr


def parse(message_type: type[M], payload: bytes | bytearray | memoryview, *, max_bytes: int | None = None) -> M:
    """Parse a protobuf payload, or raise CodecError (reason `oversized` or `unparsable`)."""
    name = message_type.DESCRIPTOR.name
    if max_bytes is not None and len(payload) > max_bytes:
        raise CodecError(name, f"payload of {len(payload)} bytes exceeds the limit of {max_bytes}", "oversized")
    message = message_type()
    try:
        message.ParseFromString(bytes(payload))
    except (DecodeError, ValueError, RuntimeError) as err:
        raise CodecError(name, f"unparsable payload of {len(payload)} bytes ({err})", "unparsable") from None
    return message
