"""JSON messages parsed without holding the interpreter long: tokens and depth bounded first, long strings cut out.

``json.loads`` holds the interpreter for the whole parse (2 s for a 57 MiB list of numbers) and recurses once per
nesting level, so both are bounded first: the bytes are scanned in 256 KiB chunks with numpy for the characters that
make JSON's structure (``, : [ ] { } " \\``), refused at once past ``MAX_JSON_TOKENS``, and the brackets outside
strings are then counted for the depth. A request holds a few hundred such characters and nests about 5 deep; its
images and arrays travel as base64 strings, which hold none.

Those strings can be megabytes long, and ``json.loads`` copies each under the interpreter lock (0.6 s for 56 MiB), so
``loads_bounded`` parses a skeleton instead: every string over ``LONG_STRING`` bytes is replaced by a placeholder before
``json.loads`` and comes back as a ``memoryview`` of the message's own bytes (no copy), which the base64 decoder reads
piece by piece. Such a string must be plain ASCII without escapes, as base64 is.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from kinrt_edge.core.errors import ObservationError

MAX_JSON_TOKENS = 100_000
MAX_JSON_DEPTH = 32
CHUNK = 1 << 18  # a scan step: short enough that the other threads (the event loop, the inference) run between steps
LONG_STRING = 1 << 16  # longer strings are cut out of the skeleton json.loads reads (a prompt is far shorter)

_STRUCTURAL = np.zeros(256, bool)
_STRUCTURAL[list(b',:[]{}"\\')] = True
QUOTE, BACKSLASH, OPEN, CLOSE = ord('"'), ord("\\"), frozenset(b"[{"), frozenset(b"]}")


def check_json_bounds(body: bytes) -> list[tuple[int, int]]:
    """``ObservationError`` when ``body`` holds more than ``MAX_JSON_TOKENS`` structural characters or nests deeper
    than ``MAX_JSON_DEPTH``; says nothing about whether it is valid JSON (``json.loads`` does, after). Returns the
    spans ``(first, end)`` of the strings longer than ``LONG_STRING`` bytes, quotes excluded."""
    data = np.frombuffer(body, np.uint8)
    positions, count = [], 0
    for start in range(0, len(data), CHUNK):
        found = np.flatnonzero(_STRUCTURAL[data[start : start + CHUNK]]) + start
        count += len(found)
        if count > MAX_JSON_TOKENS:
            raise ObservationError(
                f"a message of {len(body)} bytes holding more than {MAX_JSON_TOKENS} JSON separators, brackets and quotes; "
                "a request holds a few hundred (send arrays as base64 __numpy_array__ maps)"
            )
        positions.append(found)
    depth, in_string, escaped, opened, escapes, long_strings = 0, False, -1, 0, 0, []
    at = np.concatenate(positions) if positions else np.zeros(0, np.intp)
    for pos, char in zip(at.tolist(), data[at].tolist()):
        if pos == escaped:
            continue  # the character after a backslash, inside a string
        if in_string:
            if char == BACKSLASH:
                escaped, escapes = pos + 1, escapes + 1
            elif char == QUOTE:
                in_string = False
                if pos - opened - 1 > LONG_STRING:
                    if escapes:
                        raise ObservationError(f"a string of {pos - opened - 1} bytes with escapes; long strings carry base64 only")
                    long_strings.append((opened + 1, pos))
        elif char == QUOTE:
            in_string, opened, escapes = True, pos, 0
        elif char in OPEN:
            depth += 1
            if depth > MAX_JSON_DEPTH:
                raise ObservationError(f"the JSON message nests deeper than {MAX_JSON_DEPTH} levels; a request nests about 5")
        elif char in CLOSE:
            depth -= 1
    return long_strings


def loads_bounded(body: bytes) -> Any:
    """``json.loads(body)`` after ``check_json_bounds``, with strings over ``LONG_STRING`` bytes as ``memoryview``s of
    ``body`` (``ObservationError`` if over a bound or not UTF-8 JSON)."""
    long_strings = check_json_bounds(body)
    try:
        if not long_strings:
            return json.loads(body)
        tag = f"kinrt-long-string-{os.urandom(8).hex()}-"  # a client cannot guess it, so it cannot send one
        pieces, at = [], 0
        for i, (first, end) in enumerate(long_strings):
            pieces += [body[at:first], f"{tag}{i}".encode()]
            at = end
        pieces.append(body[at:])
        view = memoryview(body)
        spans = {f"{tag}{i}": view[first:end] for i, (first, end) in enumerate(long_strings)}
        return _put_back(json.loads(b"".join(pieces)), spans)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ObservationError(f"the message is not UTF-8 JSON ({err})") from None


def _put_back(value: Any, spans: dict[str, memoryview]) -> Any:
    """The parsed skeleton with each placeholder string replaced by its span (depth is bounded: recursion is safe)."""
    if isinstance(value, str):
        return spans.get(value, value)
    if isinstance(value, list):
        return [_put_back(v, spans) for v in value]
    if isinstance(value, dict):
        return {k: _put_back(v, spans) for k, v in value.items()}
    return value
