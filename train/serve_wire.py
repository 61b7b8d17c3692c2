"""The bytes of openpi's websocket protocol: msgpack with numpy arrays as `openpi_client.msgpack_numpy` writes them.

An array travels as a msgpack map with binary keys

    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": <numpy dtype.str, e.g. "<f4">, b"shape": [...]}

and a numpy scalar as {b"__npgeneric__": True, b"data": <the Python value>, b"dtype": <dtype.str>}; everything
else is plain msgpack (str keys, str / int / float / bool / None / lists / maps). No pickle: object, void and
complex dtypes are refused in both directions, and a decoded array must be exactly as long as its dtype and
shape say, so a frame can neither run code nor claim memory it did not send.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ALLOWED_KINDS = frozenset("biuf")  # bool, signed / unsigned int, float
MAX_NDIM = 8


class WireError(ValueError):
    """A frame that is not valid msgpack in openpi's array encoding."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ALLOWED_KINDS:
        raise TypeError(f"cannot send dtype {obj.dtype} (only bool, int, uint and float arrays travel)")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _dtype(code: Any) -> np.dtype:
    if isinstance(code, bytes):
        code = code.decode("ascii", "replace")
    if not isinstance(code, str):
        raise WireError(f"array dtype must be a numpy dtype string, got {type(code).__name__}")
    try:
        dtype = np.dtype(code)
    except TypeError as e:
        raise WireError(f"array dtype {code!r} is not a numpy dtype") from e
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"array dtype {code!r} is not allowed (expected bool, int, uint or float)")
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype, shape, data = _dtype(obj.get(b"dtype")), obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or \
                not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
            raise WireError(f"array shape must be a list of at most {MAX_NDIM} non-negative ints, got {shape!r}")
        if not isinstance(data, bytes):
            raise WireError(f"array data must be bytes, got {type(data).__name__}")
        want = math.prod(shape) * dtype.itemsize
        if len(data) != want:
            raise WireError(f"array of dtype {dtype.str} and shape {list(shape)} needs {want} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype, value = _dtype(obj.get(b"dtype")), obj.get(b"data")
        if not isinstance(value, (bool, int, float)):
            raise WireError(f"numpy scalar data must be a number, got {type(value).__name__}")
        return dtype.type(value)
    return obj


def packb(obj: Any) -> bytes:
    """`obj` (maps, lists, scalars, str, numpy arrays / scalars) as one msgpack frame."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """One msgpack frame back to Python objects, arrays as read-only numpy arrays; WireError if malformed."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except WireError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        raise WireError(f"not a msgpack frame ({type(e).__name__}: {e})") from e
