"""numpy <-> Tensor: every DType round-trips, decode is zero-copy and errors name the field."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from d2sr.core.codec import CodecError, decode, encode, parse
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.tensor_pb2 import DType, Tensor

DTYPES = [np.float32, np.float64, np.int32, np.int64, np.uint8, np.bool_]


@pytest.mark.parametrize("dtype", DTYPES)
@given(data=st.data())
def test_round_trip_every_dtype(dtype: type, data: st.DataObject) -> None:
    arr = data.draw(arrays(dtype, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5)))
    tensor = Tensor.FromString(encode(arr).SerializeToString())
    out = decode(tensor, "x", dtype=dtype, shape=arr.shape)
    assert out.shape == arr.shape and out.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(out, arr)


def test_every_wire_dtype_is_covered() -> None:
    codes = {encode(np.zeros(1, d)).dtype for d in DTYPES}
    assert codes == set(DType.values()) - {DType.DTYPE_UNSPECIFIED}


def test_empty_array_and_big_endian_input() -> None:
    empty = encode(np.zeros((0, 4), np.float32))
    assert list(empty.shape) == [0, 4] and empty.data == b""
    assert decode(empty, "e", shape=(None, 4)).shape == (0, 4)
    big = np.arange(3, dtype=">f4")
    t = encode(big)
    assert t.data == np.arange(3, dtype="<f4").tobytes()


def test_decode_is_zero_copy() -> None:
    tensor = encode(np.arange(12, dtype=np.float32).reshape(3, 4))
    out = decode(tensor, "obs")
    assert not out.flags.owndata and not out.flags.writeable


def test_errors_name_the_field() -> None:
    good = encode(np.zeros((2, 3), np.float32))
    with pytest.raises(CodecError, match=r"^obs: dtype int32, expected float32") as err:
        decode(encode(np.zeros((2, 3), np.int32)), "obs", dtype=np.float32)
    assert err.value.reason == "bad_dtype" and err.value.field == "obs"
    with pytest.raises(CodecError, match=r"^goal: shape \[2, 3\], expected \[\*, 4\]") as err:
        decode(good, "goal", shape=(None, 4))
    assert err.value.reason == "bad_shape"
    truncated = Tensor(dtype=good.dtype, shape=good.shape, data=good.data[:-1])
    with pytest.raises(CodecError, match=r"^act: 23 data bytes for shape \[2, 3\]") as err:
        decode(truncated, "act")
    assert err.value.reason == "bad_size"
    with pytest.raises(CodecError, match="unknown or unspecified dtype"):
        decode(Tensor(shape=[1], data=b"\0" * 4), "u")
    with pytest.raises(CodecError, match="negative dimension"):
        decode(Tensor(dtype=DType.DTYPE_UINT8, shape=[-1], data=b""), "n")
    with pytest.raises(CodecError, match="NaN or inf") as err:
        decode(encode(np.array([1.0, np.nan], np.float32)), "r", finite=True)
    assert err.value.reason == "non_finite"


def test_parse_rejects_garbage_and_oversized() -> None:
    ep = Episode(env_id="FetchReach-v4", actor_id="a-0")
    assert parse(Episode, ep.SerializeToString()).actor_id == "a-0"
    with pytest.raises(CodecError, match="unparsable") as err:
        parse(Episode, b"\xff\xff\xff\xff garbage")
    assert err.value.reason == "unparsable"
    with pytest.raises(CodecError, match="exceeds the limit of 10") as err:
        parse(Episode, b"x" * 11, max_bytes=10)
    assert err.value.reason == "oversized"


@given(st.binary(max_size=200))
def test_parse_never_raises_anything_but_codec_error(payload: bytes) -> None:
    with contextlib.suppress(CodecError):
        parse(Episode, payload)
