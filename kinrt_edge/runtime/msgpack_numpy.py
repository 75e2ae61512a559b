"""msgpack with numpy arrays: the wire format of openpi's websocket policy protocol.

An array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": "<f4", b"shape": [..]}``, a numpy
scalar as ``{b"__npgeneric__": True, b"data": value, b"dtype": "<f4"}`` (openpi-client's ``msgpack_numpy``, written
here again so the runtime does not depend on it). Decoding takes bytes from the network: it accepts only plain numeric
and bool dtypes (never objects, so nothing is unpickled), checks an array's declared shape against ``array_bounds``
and that the data holds exactly the shape's bytes, and refuses a list or map longer than ``MAX_LIST_ITEMS`` at its
header, before any item is unpacked; anything else is one ``ObservationError`` saying what is wrong.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.array_bounds import MAX_LIST_ITEMS, checked_shape

WIRE_KINDS = "biuf"  # bool, ints, floats: what an observation or an action chunk holds


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype} (only bool, int and float arrays travel)")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send a numpy scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _dtype(value: Any) -> np.dtype:
    try:
        dtype = np.dtype(value.decode() if isinstance(value, bytes) else value)
    except (TypeError, ValueError, UnicodeDecodeError):
        raise ObservationError(f"an array's dtype {value!r} is not a numpy dtype") from None
    if dtype.kind not in WIRE_KINDS or dtype.itemsize == 0:
        raise ObservationError(f"an array's dtype {dtype} is not allowed (only bool, int and float arrays)")
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype, data, shape = _dtype(obj.get(b"dtype")), obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes) or not isinstance(shape, list | tuple):
            raise ObservationError("an array must carry b'data' (bytes) and b'shape' (a list of sizes)")
        shape = checked_shape(shape, "ndarray")
        count = int(np.prod(shape, dtype=object))
        if count * dtype.itemsize != len(data):
            raise ObservationError(
                f"an array of shape {tuple(shape)} and dtype {dtype} needs {count * dtype.itemsize} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError):
            raise ObservationError(f"a numpy scalar's value {obj.get(b'data')!r} is not a {dtype}") from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    """One message; ``ObservationError`` for anything that is not msgpack-numpy (truncated, garbage, bad arrays)."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, max_array_len=MAX_LIST_ITEMS, max_map_len=MAX_LIST_ITEMS)
    except ObservationError:
        raise
    except msgpack.StackError:  # msgpack unpacks without recursing, up to its own fixed depth
        raise ObservationError("a msgpack message nested too deep (msgpack's limit); a request nests about 4") from None
    except ValueError as err:
        if "exceeds max_" in str(err):  # a list of millions of numbers, refused at its header
            raise ObservationError(f"a list or map of more than {MAX_LIST_ITEMS} items ({err}); send numbers as an array") from None
        raise ObservationError(f"not a msgpack message (ValueError: {str(err)[:200]})") from None
    except Exception as err:  # msgpack raises ValueError, ExtraData, FormatError, StackError, ... on bad bytes
        raise ObservationError(f"not a msgpack message ({type(err).__name__}: {str(err)[:200]})") from None
