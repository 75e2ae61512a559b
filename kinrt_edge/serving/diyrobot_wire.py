"""The DIYRobot's TCP policy protocol: frames, and arrays and images inside JSON.

A message is a 4-byte big-endian length, then that many bytes of UTF-8 JSON. Arrays travel as
``{"__numpy_array__": true, "data": base64 of the raw bytes, "dtype": "float32", "shape": [14]}`` (the KinRT host
code's encoding) or as plain lists of numbers; an image as such an array (uint8, CHW or HWC) or as a base64 string of
a JPEG or PNG file (the DIYRobot's client sends JPEG). Requests and replies::

    {"cmd": "predict", "obs": {"images": {"cam_high": ..., ...}, "state": [14 numbers], "prompt": "..."}}
        -> {"ok": true, "actions": {"__numpy_array__": ...} (H, 14), "expert", "router_probs", "server_timing", ...}
    {"cmd": "metadata"} -> {"ok": true, "metadata": {...}}     {"cmd": "ping"} -> {"ok": true}
    {"cmd": "auth", "api_key": "..."} -> {"ok": true}   (first, when the server has a key: tcp_server.py)
    anything that cannot be served -> {"ok": false, "error": "<what is wrong>"}

Nothing is decoded before it is bounded: the message's JSON tokens and depth (``json_bounds``), an array's declared
shape (``array_bounds``), an image file's declared width and height (``image_header``).
"""

from __future__ import annotations

import base64
import binascii
import json
import struct

import cv2
import numpy as np

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.array_bounds import MAX_IMAGE_SIDE, checked_shape
from kinrt_edge.serving.image_header import image_size
from kinrt_edge.serving.json_bounds import loads_bounded

HEADER = struct.Struct(">I")
ARRAY_TAG = "__numpy_array__"
JSON_KINDS = "biuf"
B64_PIECE = 1 << 20  # base64 characters per decoding step (a multiple of 4)


def frame(message: dict) -> bytes:
    body = json.dumps(message, default=_to_json, allow_nan=False).encode()
    return HEADER.pack(len(body)) + body


def _to_json(obj):
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def encode_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    return {ARRAY_TAG: True, "data": base64.b64encode(array.tobytes()).decode(), "dtype": array.dtype.name, "shape": list(array.shape)}


def decode_array(obj: dict, key: str) -> np.ndarray:
    """A tagged array -> numpy, its dtype, shape and length checked before a byte of its base64 is decoded."""
    try:
        dtype = np.dtype(obj.get("dtype"))
    except (TypeError, ValueError):
        raise ObservationError(f"{key}: an array needs a numpy 'dtype' and base64 'data', got dtype {obj.get('dtype')!r}"[:300]) from None
    shape = obj.get("shape")
    if dtype.kind not in JSON_KINDS or not isinstance(shape, list):
        raise ObservationError(f"{key}: an array needs a numeric dtype and a list of sizes as shape, got {dtype} {shape!r}"[:300])
    shape = checked_shape(shape, key)
    text = _base64_text(obj.get("data", ""), key)
    needed = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if base64_length(text) != needed:
        raise ObservationError(f"{key}: an array of shape {tuple(shape)} and dtype {dtype} needs {needed} bytes, got {base64_length(text)}")
    return np.frombuffer(decode_base64(text, key), dtype=dtype).reshape(shape)


def _base64_text(value, key: str) -> bytes | memoryview:
    """A JSON string (or the message's own bytes, for a long one: json_bounds) as ASCII bytes."""
    if isinstance(value, memoryview):
        return value
    try:
        return value.encode("ascii")
    except (AttributeError, UnicodeEncodeError):
        raise ObservationError(f"{key}: expected base64 text, got {type(value).__name__}") from None


def base64_length(text: bytes | memoryview) -> int:
    """The bytes that base64 ``text`` decodes to, from its length and padding (-1 if its length is not base64's)."""
    if len(text) % 4:
        return -1
    return len(text) // 4 * 3 - (len(text) > 0 and text[-1:] == b"=") - (len(text) > 1 and text[-2:-1] == b"=")


def decode_base64(text: bytes | memoryview, key: str, what: str = "the data is not base64") -> bytes:
    """Strict base64 (no whitespace, padding only at the end), decoded ``B64_PIECE`` characters at a time: the C
    decoder holds the interpreter while it runs, so other threads run between pieces (50 MiB are ~1 s here)."""
    pieces = []
    try:
        for at in range(0, len(text), B64_PIECE):
            piece = text[at : at + B64_PIECE]
            if at + B64_PIECE < len(text) and piece[-1:] == b"=":
                raise binascii.Error("padding before the end")
            pieces.append(binascii.a2b_base64(piece, strict_mode=True))
    except binascii.Error as err:
        raise ObservationError(f"{key}: {what} ({err})") from None
    return b"".join(pieces)


def decode_image_file(text, key: str) -> np.ndarray:
    """base64 JPEG/PNG -> uint8 (H, W, 3) RGB."""
    raw = decode_base64(_base64_text(text, key), key, f"expected a base64 JPEG or a {ARRAY_TAG} array; the text is not base64")
    size = image_size(raw)
    if size is None:
        raise ObservationError(f"{key}: the base64 data is not a JPEG or PNG file with a readable header ({len(raw)} bytes)")
    if not all(0 < n <= MAX_IMAGE_SIDE for n in size):
        raise ObservationError(
            f"{key}: a {size[0]}x{size[1]} image file; each side must be 1 to {MAX_IMAGE_SIDE} (refused before decoding)"
        )
    image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ObservationError(f"{key}: the base64 data is not a JPEG or PNG image OpenCV can decode ({len(raw)} bytes)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def decode_observation(obs) -> dict:
    """JSON observation -> the map ``serving.request.parse_request`` checks (arrays and images as numpy)."""
    if not isinstance(obs, dict):
        raise ObservationError(f"obs: expected a map of observation keys (images, state, prompt), got {type(obs).__name__}")
    out = {}
    for key, value in obs.items():
        if key == "images" and isinstance(value, dict):
            value = {name: _image(v, f"images.{name}") for name, v in value.items()}
        elif isinstance(value, dict) and value.get(ARRAY_TAG):
            value = decode_array(value, key)
        out[key] = value
    return out


def _image(value, key: str):
    if isinstance(value, str | memoryview):  # a long string comes as a view of the message (json_bounds)
        return decode_image_file(value, key)
    if isinstance(value, dict) and value.get(ARRAY_TAG):
        return decode_array(value, key)
    return value  # anything else is refused by the request check, naming the key


def parse_message(body: bytes) -> dict:
    message = loads_bounded(body)
    if not isinstance(message, dict) or not isinstance(message.get("cmd"), str):
        raise ObservationError('a message is a JSON object with "cmd" (predict, metadata or ping)')
    return message
