"""Message codec of the coupling transport: plain dicts <-> msgpack bytes.

Every message exchanged between the participants is a ``dict`` with ``str``
keys whose values are built from:

* ``None``, ``bool``, ``int`` (64-bit range: -2**63 .. 2**64-1), ``float``,
  ``str``, ``bytes`` (``bytearray`` is accepted and comes back as ``bytes``);
* ``list`` / ``tuple`` (both come back as ``list``) and nested ``dict`` with
  ``str`` keys;
* numpy scalars of a supported dtype (sent as the equivalent Python scalar,
  so they come back as ``bool`` / ``int`` / ``float``);
* numpy arrays of dtype bool, int8/16/32/64, uint8/16/32/64, float32 or
  float64, of any shape (including 0-d and empty).

Arrays travel as a msgpack ExtType (code :data:`NDARRAY_EXT`) whose data is a
small binary header (dtype string, shape) followed by the C-contiguous
little-endian bytes of the array.  Decoding gives back a *writable* ndarray
of the same dtype and shape (native byte order).

Nothing else is accepted: there is no pickle or any other code path that can
run code on decode.  Unsupported values raise :class:`common.errors.CodecError`
naming the offending type and its key path (e.g. ``msg['state']['u'][3]``).
Messages larger than ``max_bytes`` (default :data:`MAX_MESSAGE_BYTES`) are
refused on both sides, and corrupt input raises ``CodecError`` rather than
any msgpack/numpy exception.  (The one foreign value decode lets through is
msgpack's own timestamp extension, -1, which comes back as a harmless
``msgpack.Timestamp``; encode never produces it.)
"""
from __future__ import annotations

import struct
from typing import Any

import msgpack
import numpy as np

from common.errors import CodecError

__all__ = ["MAX_MESSAGE_BYTES", "NDARRAY_EXT", "SUPPORTED_DTYPES", "encode", "decode"]

#: Largest encoded message accepted by :func:`encode` and :func:`decode`
#: (256 MiB).  Coupling messages are kB to a few MB; a message near this limit
#: is a bug (e.g. a whole mesh sent every step) and would stall the link for
#: seconds, so it is refused instead of being sent.
MAX_MESSAGE_BYTES = 256 * 2**20

#: msgpack extension type code used for numpy arrays (application range 0..127).
NDARRAY_EXT = 1

#: The array dtypes that may cross the wire, keyed by their canonical
#: little-endian ``dtype.str`` as written in the array header.
SUPPORTED_DTYPES: dict[str, np.dtype] = {
    np.dtype(t).newbyteorder("<").str: np.dtype(t)
    for t in (
        np.bool_,
        np.int8, np.int16, np.int32, np.int64,
        np.uint8, np.uint16, np.uint32, np.uint64,
        np.float32, np.float64,
    )
}
_SUPPORTED_NATIVE = frozenset(SUPPORTED_DTYPES.values())

# Nesting deeper than this is refused with a path instead of a RecursionError
# (msgpack itself stops at 512; real messages are 2-4 levels deep).
_MAX_DEPTH = 64

# int range msgpack can represent (int64 for negatives, uint64 for positives).
_INT_MIN = -(2**63)
_INT_MAX = 2**64 - 1

# Exact types accepted as leaves without further checks (fast path of the walk).
_PLAIN_LEAVES = frozenset({type(None), bool, float, str, bytes, bytearray})

# Array header inside the ExtType data: u8 length of the dtype string, the
# dtype string (ASCII, e.g. b"<f8"), u8 ndim, ndim little-endian uint64
# dimensions; then the raw C-order little-endian bytes.  The hot path is kept
# to a handful of C calls: after the blocking wait of a round trip the CPU
# caches are cold, and then every extra numpy call costs microseconds
# (measured, encode+decode of {"i": 0, "x": 1024 float64}: 6-8 us back to
# back, 22-51 us right after a 0.1-1 ms sleep; a plain 8 kB bytes value
# 2-3 us and 5-20 us).
#
# _ENC_PREFIX is keyed by the wire (little-endian) dtypes, which are the native ones on
# little-endian hosts; anything else (big-endian arrays) takes the slow path.
_ENC_PREFIX: dict[np.dtype, bytes] = {
    np.dtype(code): bytes([len(code)]) + code.encode("ascii") for code in SUPPORTED_DTYPES
}
_DEC_DTYPE: dict[bytes, np.dtype] = {
    code.encode("ascii"): np.dtype(code) for code in SUPPORTED_DTYPES
}
_SHAPE_STRUCTS = [struct.Struct(f"<B{n}Q") for n in range(65)]  # ndim 0..64 (numpy 2 limit)


def _path_str(path: tuple) -> str:
    """Render a key path as Python subscript syntax, e.g. ``msg['a'][2]``."""
    return "msg" + "".join(f"[{k!r}]" for k in path)


def _charge(budget: list, nbytes: int, max_bytes: int, path) -> None:
    """Add an array's bytes to the message's budget; CodecError once the arrays exceed max_bytes."""
    budget[0] += nbytes
    if budget[0] > max_bytes:
        raise CodecError(f"message too large: arrays alone are {budget[0]} bytes "
                         f"(at {_path_str(path)}), limit is {max_bytes} bytes")


def _check(obj: Any, path: tuple, depth: int, budget: list[int], max_bytes: int) -> None:
    """Validate ``obj`` recursively; raise CodecError naming type and key path.

    ``budget`` holds the running total of array bytes so that a message that
    is obviously oversize is refused before anything is packed.
    """
    t = type(obj)
    if t in _PLAIN_LEAVES:
        return
    if t is np.ndarray and obj.dtype in _ENC_PREFIX:  # fast path: the usual payload
        _charge(budget, obj.nbytes, max_bytes, path)
        return
    if t is int:
        if not _INT_MIN <= obj <= _INT_MAX:
            raise CodecError(
                f"int {obj} at {_path_str(path)} is outside the 64-bit range msgpack can carry"
            )
        return
    if depth > _MAX_DEPTH:
        raise CodecError(f"message nested deeper than {_MAX_DEPTH} levels at {_path_str(path)}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CodecError(
                    f"dict key {k!r} of type {type(k).__name__} at {_path_str(path)}: "
                    "only str keys are allowed"
                )
            if type(v) not in _PLAIN_LEAVES:
                _check(v, path + (k,), depth + 1, budget, max_bytes)
        return
    if isinstance(obj, (list, tuple)) and not isinstance(obj, msgpack.ExtType):
        # (ExtType is a namedtuple, but msgpack would pack it as a raw extension.)
        # Inline fast path: long lists of floats/str must not cost a call each.
        for i, v in enumerate(obj):
            if type(v) not in _PLAIN_LEAVES:
                _check(v, path + (i,), depth + 1, budget, max_bytes)
        return
    if isinstance(obj, np.ndarray):
        if isinstance(obj, np.ma.MaskedArray):
            raise CodecError(f"unsupported type numpy.ma.MaskedArray at {_path_str(path)}")
        if obj.dtype not in _SUPPORTED_NATIVE and obj.dtype.newbyteorder("=") not in _SUPPORTED_NATIVE:
            raise CodecError(
                f"unsupported array dtype {obj.dtype} at {_path_str(path)}; "
                f"allowed: {', '.join(str(d) for d in SUPPORTED_DTYPES.values())}"
            )
        _charge(budget, obj.nbytes, max_bytes, path)
        return
    if isinstance(obj, (str, bytes, bytearray)):  # subclasses, e.g. numpy.str_ / numpy.bytes_
        return
    if isinstance(obj, np.generic):
        if obj.dtype not in _SUPPORTED_NATIVE:
            raise CodecError(f"unsupported numpy scalar type numpy.{t.__name__} at {_path_str(path)}")
        return
    if isinstance(obj, float):  # float subclasses
        return
    if isinstance(obj, int):  # int subclasses (IntEnum, ...): same range rule
        _check(int(obj), path, depth, budget, max_bytes)
        return
    raise CodecError(f"unsupported type {t.__module__}.{t.__qualname__} at {_path_str(path)}")


def _pack_array(arr: np.ndarray) -> msgpack.ExtType:
    """Pack an ndarray as ExtType(NDARRAY_EXT, header + C-order little-endian bytes)."""
    prefix = _ENC_PREFIX.get(arr.dtype)
    if prefix is None:  # supported dtype in big-endian order: byte-swap to the wire order
        arr = arr.astype(arr.dtype.newbyteorder("<"))
        prefix = _ENC_PREFIX[arr.dtype]
    shape = arr.shape
    # tobytes() gives C order whatever the memory layout (copies a view if needed).
    return msgpack.ExtType(
        NDARRAY_EXT, prefix + _SHAPE_STRUCTS[len(shape)].pack(len(shape), *shape) + arr.tobytes()
    )


def _default(obj: Any) -> Any:
    """msgpack ``default`` hook: arrays -> ExtType, numpy scalars -> Python scalars."""
    if isinstance(obj, np.ndarray):
        return _pack_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    # Unreachable after _check; kept so msgpack never silently drops a value.
    raise CodecError(f"unsupported type {type(obj).__qualname__}")


def _unpack_array(data: bytes) -> np.ndarray:
    """Inverse of :func:`_pack_array`; raises CodecError on any inconsistency.

    Returns a new, writable, C-contiguous array (native order on little-endian hosts).
    """
    try:
        ncode = data[0]
        dtype = _DEC_DTYPE.get(data[1:1 + ncode])
        if dtype is None:
            raise CodecError(f"corrupt array header: unsupported dtype {data[1:1 + ncode]!r}")
        st = _SHAPE_STRUCTS[data[1 + ncode]]
        shape = st.unpack_from(data, 1 + ncode)[1:]
        # frombuffer of immutable bytes is read-only; .copy() makes it writable.
        return np.frombuffer(data, dtype, offset=1 + ncode + st.size).reshape(shape).copy()
    except CodecError:
        raise
    except (IndexError, struct.error, ValueError) as exc:  # truncated header, size mismatch
        raise CodecError(f"corrupt array: {exc}") from None


def _ext_hook(code: int, data: bytes) -> Any:
    """msgpack ``ext_hook``: only the ndarray extension is known."""
    if code == NDARRAY_EXT:
        return _unpack_array(data)
    raise CodecError(f"corrupt message: unknown msgpack extension type {code}")


def _object_hook(d: dict) -> dict:
    """Refuse bytes map keys (msgpack's strict_map_key still lets them through)."""
    for k in d:
        if not isinstance(k, str):
            raise CodecError(f"corrupt message: map key {k!r} is not a str")
    return d


def encode(msg: dict, *, max_bytes: int = MAX_MESSAGE_BYTES) -> bytes:
    """Encode a message dict to msgpack bytes.

    Raises CodecError if ``msg`` is not a dict, holds an unsupported value
    (the error names its type and key path) or encodes to more than
    ``max_bytes`` bytes.
    """
    if not isinstance(msg, dict):
        raise CodecError(f"a message must be a dict, got {type(msg).__qualname__}")
    _check(msg, (), 0, [0], max_bytes)
    try:
        data = msgpack.packb(msg, default=_default, use_bin_type=True, datetime=False)
    except CodecError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:  # defensive: _check covers these
        raise CodecError(f"cannot encode message: {exc}") from None
    if len(data) > max_bytes:
        raise CodecError(f"message too large: {len(data)} bytes encoded, limit is {max_bytes} bytes")
    return data


def decode(data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """Decode msgpack bytes produced by :func:`encode` back to a dict.

    Raises CodecError if the input is larger than ``max_bytes``, is not valid
    msgpack of the supported form (truncated, trailing bytes, unknown
    extension, bad array header, non-str key) or its top level is not a map.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"can only decode bytes, got {type(data).__qualname__}")
    n = data.nbytes if isinstance(data, memoryview) else len(data)
    if n > max_bytes:
        raise CodecError(f"message too large: {n} bytes received, limit is {max_bytes} bytes")
    try:
        msg = msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=_ext_hook,
            object_hook=_object_hook,
            timestamp=0,
        )
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises ValueError, ExtraData, FormatError, StackError, ...
        raise CodecError(f"corrupt message ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, dict):
        raise CodecError(f"corrupt message: top level is {type(msg).__qualname__}, expected a map")
    return msg
