"""The msgpack-numpy codec: openpi's wire layout byte for byte, and every malformed message refused by name."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb


def openpi_layout(array: np.ndarray) -> dict:
    """openpi-client's encoding of an array, written out by hand from its msgpack_numpy.py."""
    return {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": array.dtype.str, b"shape": list(array.shape)}


@pytest.mark.parametrize("dtype", ["uint8", "float32", "float64", "int64", "bool", ">f4"])
def test_arrays_travel_in_openpi_layout_and_come_back_equal(dtype):
    array = (np.arange(24).reshape(2, 3, 4) % 7).astype(dtype)
    wire = packb({"images": {"cam_high": array}, "prompt": "x"})
    assert wire == msgpack.packb({"images": {"cam_high": openpi_layout(array)}, "prompt": "x"})
    back = unpackb(wire)["images"]["cam_high"]
    assert back.dtype == array.dtype and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


def test_numpy_scalars_keep_their_dtype():
    back = unpackb(packb({"a": np.float32(1.5), "b": np.int64(-3)}))
    assert back == {"a": 1.5, "b": -3} and type(back["a"]) is np.float32 and type(back["b"]) is np.int64


def test_object_arrays_are_never_sent():
    with pytest.raises(TypeError, match="dtype object"):
        packb({"x": np.array([{}, 1], dtype=object)})


@pytest.mark.parametrize(
    "message, match",
    [
        (b"\xc1\x00garbage", "not a msgpack message"),
        (msgpack.packb({"state": [1, 2, 3]})[:-2], "not a msgpack message"),  # truncated
        (msgpack.packb({1: "int key"}), "not a msgpack message"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}), "needs 8 bytes, got 7"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}), "not allowed"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "no-such", b"shape": [0]}), "not a numpy dtype"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "not a list of sizes"),
        (msgpack.packb({b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [1]}), "b'data'"),
        (msgpack.packb({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}), "not a float32"),
    ],
)
def test_malformed_messages_are_one_clear_error(message, match):
    with pytest.raises(ObservationError, match=match):
        unpackb(message)


def test_random_bytes_never_escape_as_anything_but_an_observation_error():
    rng = np.random.default_rng(0)
    good = packb({"state": np.zeros(14, np.float32), "prompt": "x"})
    for _ in range(300):  # flipped bytes in a real message, and pure noise
        data = bytearray(good)
        for i in rng.integers(0, len(data), 3):
            data[i] = rng.integers(0, 256)
        for blob in (bytes(data), rng.bytes(int(rng.integers(1, 64)))):
            try:
                unpackb(blob)
            except ObservationError:
                pass
