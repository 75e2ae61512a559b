"""A JSON message's size in tokens and its nesting depth, checked on its bytes before ``json.loads`` reads it.

``json.loads`` holds the interpreter for the whole parse (2 s for a 57 MiB list of numbers) and recurses once per
nesting level, so both are bounded first: the bytes are scanned in 256 KiB chunks with numpy for the characters that
make JSON's structure (``, : [ ] { } " \\``), refused at once past ``MAX_JSON_TOKENS``, and the brackets outside
strings are then counted for the depth. A request holds a few hundred such characters and nests about 5 deep; its
images and arrays travel as base64 strings, which hold none.
"""

from __future__ import annotations

import numpy as np

from kinrt_edge.core.errors import ObservationError

MAX_JSON_TOKENS = 100_000
MAX_JSON_DEPTH = 32
CHUNK = 1 << 18  # a scan step: short enough that the other threads (the event loop, the inference) run between steps

_STRUCTURAL = np.zeros(256, bool)
_STRUCTURAL[list(b',:[]{}"\\')] = True
QUOTE, BACKSLASH, OPEN, CLOSE = ord('"'), ord("\\"), frozenset(b"[{"), frozenset(b"]}")


def check_json_bounds(body: bytes) -> None:
    """``ObservationError`` when ``body`` holds more than ``MAX_JSON_TOKENS`` structural characters or nests deeper
    than ``MAX_JSON_DEPTH``; says nothing about whether it is valid JSON (``json.loads`` does, after)."""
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
    depth, in_string, escaped = 0, False, -1
    at = np.concatenate(positions) if positions else np.zeros(0, np.intp)
    for pos, char in zip(at.tolist(), data[at].tolist()):
        if pos == escaped:
            continue  # the character after a backslash, inside a string
        if in_string:
            if char == BACKSLASH:
                escaped = pos + 1
            elif char == QUOTE:
                in_string = False
        elif char == QUOTE:
            in_string = True
        elif char in OPEN:
            depth += 1
            if depth > MAX_JSON_DEPTH:
                raise ObservationError(f"the JSON message nests deeper than {MAX_JSON_DEPTH} levels; a request nests about 5")
        elif char in CLOSE:
            depth -= 1
