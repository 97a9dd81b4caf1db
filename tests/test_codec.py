"""Tests of the msgpack message codec (common.transport.codec).

Round trips of every supported dtype and of nested structures, and the
rejection (always CodecError) of unsupported types, oversize messages,
corrupt bytes and non-dict top levels.  All random data comes from seeded
generators.
"""
from __future__ import annotations

import datetime
import decimal
import enum
import math
import random

import msgpack
import numpy as np
import pytest

from common.errors import CodecError
from common.transport import codec
from common.transport.codec import MAX_MESSAGE_BYTES, decode, encode

SUPPORTED = [
    np.bool_,
    np.int8, np.int16, np.int32, np.int64,
    np.uint8, np.uint16, np.uint32, np.uint64,
    np.float32, np.float64,
]
SHAPES = [(), (0,), (1,), (7,), (3, 4), (2, 0, 3), (2, 3, 4)]


def _random_array(rng: np.random.Generator, dtype, shape) -> np.ndarray:
    """Random values covering the dtype's range (extremes included for ints)."""
    dtype = np.dtype(dtype)
    if dtype.kind == "b":
        return rng.integers(0, 2, size=shape).astype(bool)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        a = rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
        if a.size >= 2:
            a.flat[0], a.flat[1] = info.min, info.max
        return a
    a = rng.standard_normal(size=shape).astype(dtype) * dtype.type(1e3)
    if a.size >= 3:
        a.flat[0], a.flat[1], a.flat[2] = np.inf, -np.inf, np.finfo(dtype).tiny
    return np.asarray(a)


def _roundtrip(msg: dict) -> dict:
    return decode(encode(msg))


# ----------------------------------------------------------------- arrays
@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("dtype", SUPPORTED, ids=lambda d: np.dtype(d).name)
def test_array_roundtrip_every_dtype_and_shape(dtype, shape):
    rng = np.random.default_rng(0)
    a = _random_array(rng, dtype, shape)
    b = _roundtrip({"a": a})["a"]
    assert isinstance(b, np.ndarray)
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(b, a)
    assert b.flags.c_contiguous
    # Decoded arrays must be writable and independent of the wire buffer.
    assert b.flags.writeable
    if b.size:
        b.flat[0] = b.flat[-1]


def test_array_nan_bits_preserved():
    a = np.array([np.nan, -0.0, 1.5], dtype=np.float64)
    b = _roundtrip({"a": a})["a"]
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("dtype", [np.int16, np.int64, np.uint32, np.float32, np.float64],
                         ids=lambda d: np.dtype(d).name)
def test_non_contiguous_fortran_and_big_endian_inputs(dtype):
    rng = np.random.default_rng(0)
    a = _random_array(rng, dtype, (6, 5))
    views = {
        "strided": a[::2, ::-2],
        "fortran": np.asfortranarray(a),
        "transposed": a.T,
        "big_endian": a.astype(np.dtype(dtype).newbyteorder(">")),
    }
    out = _roundtrip(views)
    for name, v in views.items():
        np.testing.assert_array_equal(out[name], v, err_msg=name)
        assert out[name].shape == v.shape, name
        # Wire order is little endian; decoded dtype is the native one.
        assert out[name].dtype == np.dtype(dtype), name
        assert out[name].flags.c_contiguous and out[name].flags.writeable, name


def test_wire_format_is_ext_type_with_le_bytes():
    a = np.arange(4, dtype=np.dtype(">i4"))
    raw = msgpack.unpackb(encode({"a": a}), ext_hook=lambda c, d: (c, d))
    code, data = raw["a"]
    assert code == codec.NDARRAY_EXT
    assert data.endswith(np.arange(4, dtype="<i4").tobytes())
    assert b"<i4" in data


# ----------------------------------------------------- nested structures
def test_nested_structure_roundtrip():
    rng = np.random.default_rng(0)
    msg = {
        "none": None,
        "t": True,
        "f": False,
        "ints": [0, -1, 1, -(2**63), 2**64 - 1, 2**31],
        "floats": [0.0, -2.5, 1e-300, math.inf, -math.inf],
        "str": "déplacement ∂u/∂t",
        "empty": {"list": [], "dict": {}, "str": "", "bytes": b""},
        "bytes": bytes(range(256)),
        "bytearray": bytearray(b"\x00\x01"),
        "tuple": (1, "two", 3.0),
        "deep": {"a": {"b": {"c": [1, [2, [3, {"d": np.arange(3)}]]]}}},
        "arrays": [_random_array(rng, t, (2, 3)) for t in SUPPORTED],
        "state": {"u": rng.standard_normal((10, 3)), "ids": np.arange(10, dtype=np.int64)},
    }
    out = _roundtrip(msg)
    assert out["none"] is None and out["t"] is True and out["f"] is False
    assert out["ints"] == msg["ints"] and all(type(i) is int for i in out["ints"])
    assert out["floats"] == msg["floats"]
    assert out["str"] == msg["str"]
    assert out["empty"] == {"list": [], "dict": {}, "str": "", "bytes": b""}
    assert out["bytes"] == msg["bytes"] and out["bytearray"] == b"\x00\x01"
    assert out["tuple"] == [1, "two", 3.0]  # tuples come back as lists
    np.testing.assert_array_equal(out["deep"]["a"]["b"]["c"][1][1][1]["d"], np.arange(3))
    for a, b in zip(msg["arrays"], out["arrays"]):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(out["state"]["u"], msg["state"]["u"])
    np.testing.assert_array_equal(out["state"]["ids"], msg["state"]["ids"])


def test_nan_float_roundtrip():
    assert math.isnan(_roundtrip({"x": math.nan})["x"])


@pytest.mark.parametrize(
    "value, expected, typ",
    [
        (np.bool_(True), True, bool),
        (np.int8(-5), -5, int),
        (np.uint64(2**64 - 1), 2**64 - 1, int),
        (np.int64(-(2**63)), -(2**63), int),
        (np.float32(1.5), 1.5, float),
        (np.float64(0.1), 0.1, float),
    ],
    ids=lambda v: type(v).__name__,
)
def test_numpy_scalars_become_python_scalars(value, expected, typ):
    out = _roundtrip({"v": value, "l": [value]})
    assert out["v"] == expected and type(out["v"]) is typ
    assert out["l"] == [expected] and type(out["l"][0]) is typ


def test_str_subclasses_and_int_enum_accepted():
    class Color(enum.IntEnum):
        RED = 3

    out = _roundtrip({"s": np.str_("abc"), "e": Color.RED})
    assert out == {"s": "abc", "e": 3}


# -------------------------------------------------------------- rejection
@pytest.mark.parametrize(
    "array",
    [
        np.array([1, "x", None], dtype=object),
        np.array([1 + 2j]),
        np.zeros(3, dtype=[("a", "f8"), ("b", "i4")]),
        np.zeros(3, dtype=np.float16),
        np.array(["ab", "c"]),
        np.array([b"ab"]),
        np.array(["2020-01-01"], dtype="datetime64[D]"),
        np.zeros(2, dtype=np.longdouble) if np.dtype(np.longdouble).itemsize > 8 else np.zeros(2, "m8[s]"),
    ],
    ids=lambda a: str(a.dtype),
)
def test_unsupported_array_dtypes_rejected_with_path(array):
    with pytest.raises(CodecError) as err:
        encode({"outer": {"list": [0, array]}})
    assert "msg['outer']['list'][1]" in str(err.value)
    assert "dtype" in str(err.value)


def test_masked_array_rejected():
    with pytest.raises(CodecError, match="MaskedArray"):
        encode({"m": np.ma.masked_array([1.0, 2.0], mask=[0, 1])})


class _Evil:
    """Would run code if the codec ever fell back to pickle."""

    def __reduce__(self):  # pragma: no cover - must never be called
        raise AssertionError("pickle was used")


@pytest.mark.parametrize(
    "value, type_name",
    [
        ({1, 2}, "set"),
        (frozenset(), "frozenset"),
        (1 + 2j, "complex"),
        (object(), "object"),
        (_Evil(), "_Evil"),
        (datetime.datetime(2020, 1, 1), "datetime"),
        (decimal.Decimal("1.5"), "Decimal"),
        (np.complex128(1j), "complex128"),
        (np.float16(1.0), "float16"),
        (np.datetime64("2020-01-01"), "datetime64"),
        (memoryview(b"ab"), "memoryview"),
        (msgpack.ExtType(5, b"x"), "ExtType"),
        (range(3), "range"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_unknown_types_rejected_with_type_and_path(value, type_name):
    with pytest.raises(CodecError) as err:
        encode({"a": [{"b": value}]})
    text = str(err.value)
    assert type_name in text
    assert "msg['a'][0]['b']" in text


@pytest.mark.parametrize("key", [1, 2.5, (1, 2), b"bytes", None])
def test_non_str_keys_rejected(key):
    with pytest.raises(CodecError, match=r"only str keys.*|key"):
        encode({"ok": {key: 1}})


@pytest.mark.parametrize("value", [2**64, -(2**63) - 1, 10**30])
def test_int_out_of_64_bit_range_rejected(value):
    with pytest.raises(CodecError, match="64-bit"):
        encode({"x": [value]})


def test_too_deep_nesting_rejected():
    msg: dict = {}
    cur = msg
    for _ in range(200):
        cur["n"] = {}
        cur = cur["n"]
    with pytest.raises(CodecError, match="deeper"):
        encode(msg)


@pytest.mark.parametrize("top", [[1, 2], (1,), "s", b"b", 3, None, np.arange(3)],
                         ids=lambda v: type(v).__name__)
def test_non_dict_top_level_rejected(top):
    with pytest.raises(CodecError, match="must be a dict"):
        encode(top)
    if not isinstance(top, np.ndarray):
        with pytest.raises(CodecError, match="top level"):
            decode(msgpack.packb(top))


# -------------------------------------------------------------- size limit
def test_default_limit_is_256_mib():
    assert MAX_MESSAGE_BYTES == 256 * 2**20


def test_oversize_encode_rejected_with_size_and_limit():
    a = np.zeros(1000)  # 8000 bytes of array data
    with pytest.raises(CodecError) as err:
        encode({"a": a}, max_bytes=4096)
    assert "8000" in str(err.value) and "4096" in str(err.value)
    # Non-array payload over the limit is caught after packing.
    with pytest.raises(CodecError) as err:
        encode({"s": "x" * 5000}, max_bytes=4096)
    assert "4096" in str(err.value)
    # Exactly at the limit passes.
    data = encode({"s": "x"})
    assert decode(encode({"s": "x"}, max_bytes=len(data))) == {"s": "x"}


def test_oversize_decode_rejected_with_size_and_limit():
    data = encode({"a": np.zeros(1000)})
    with pytest.raises(CodecError) as err:
        decode(data, max_bytes=1000)
    assert str(len(data)) in str(err.value) and "1000" in str(err.value)


# ---------------------------------------------------------------- corrupt
def test_corrupt_random_bytes_raise_codec_error():
    rng = random.Random(0)
    for _ in range(200):
        blob = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        try:
            out = decode(blob)
        except CodecError:
            continue
        assert isinstance(out, dict)  # rare valid msgpack map: fine


def test_bit_flips_and_truncations_raise_only_codec_error():
    good = encode({"i": 7, "u": np.arange(12.0).reshape(3, 4), "s": "text"})
    rng = random.Random(0)
    for _ in range(1000):
        bad = bytearray(good)
        for _ in range(rng.randint(1, 4)):
            bad[rng.randrange(len(bad))] = rng.randrange(256)
        if rng.random() < 0.3:
            bad = bad[: rng.randrange(len(bad))]
        try:
            out = decode(bytes(bad))
        except CodecError:
            continue
        assert isinstance(out, dict)


def _ext(data: bytes) -> bytes:
    """A message whose value 'a' is an ndarray extension with the given raw data."""
    return msgpack.packb({"a": msgpack.ExtType(codec.NDARRAY_EXT, data)})


@pytest.mark.parametrize(
    "blob",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        encode({"a": 1})[:-1],  # truncated
        encode({"a": 1}) + b"\x00",  # trailing bytes
        msgpack.packb({"a": msgpack.ExtType(99, b"xyz")}),  # unknown extension
        # Array headers: len(dtype), dtype, ndim, ndim x uint64 dims, then data.
        _ext(b"\x03<c8\x01" + (1).to_bytes(8, "little") + bytes(8)),  # complex dtype
        _ext(b"\x03<f8\x01" + (5).to_bytes(8, "little") + bytes(8)),  # 5 dims, 1 value
        _ext(b"\x03<f8"),  # header cut after the dtype
        _ext(b"\x03<O8\x00"),  # object dtype
        msgpack.packb({b"bytes-key": 1}),
        msgpack.packb({1: 1}),
        b"\x81\xa1a\xa2\xff\xfe",  # invalid utf-8 in a str
    ],
    ids=["empty", "reserved", "truncated", "trailing", "unknown-ext", "complex-dtype",
         "shape-size-mismatch", "header-cut", "object-dtype", "bytes-key", "int-key", "bad-utf8"],
)
def test_specific_corruptions_rejected(blob):
    with pytest.raises(CodecError):
        decode(blob)


@pytest.mark.parametrize("value", ["str", 3, None, [b"x"]], ids=repr)
def test_decode_rejects_non_bytes_input(value):
    with pytest.raises(CodecError):
        decode(value)


def test_decode_accepts_bytearray_and_memoryview():
    data = encode({"a": np.arange(3)})
    for buf in (bytearray(data), memoryview(data)):
        np.testing.assert_array_equal(decode(buf)["a"], np.arange(3))


def test_no_pickle_in_codec():
    src = open(codec.__file__, encoding="utf-8").read()
    assert "import pickle" not in src and "allow_pickle" not in src
