"""The API key of ``serve --api-key`` and ``run --policy ... --api-key`` (both also read $KINRT_EDGE_API_KEY).

It travels as openpi-client's ``WebsocketClientPolicy(api_key=KEY)`` sends it, the handshake header
``Authorization: Api-Key KEY``; the server (kinrt_edge/serving) and the robot's client (kinrt_edge/runtime/remote_policy.py)
share this one definition. Keys are compared in constant time, so a wrong key's answer says nothing of the right one.
"""

from __future__ import annotations

import hmac

from kinrt_edge.core.errors import ConfigError

API_KEY_ENV = "KINRT_EDGE_API_KEY"
SCHEME = "Api-Key"


def check_api_key(key: str | None) -> str | None:
    """The key (None: none); one that cannot travel in an HTTP header is a ConfigError, which never shows the key."""
    if key is not None and (not key or not all("!" <= c <= "~" for c in key)):
        raise ConfigError(
            f"--api-key (or ${API_KEY_ENV}): expected visible ASCII characters without spaces (the key travels in an HTTP "
            f"header), got {len(key)} characters" + ("" if key else " (an empty key)")
        )
    return key


def authorization_header(key: str) -> dict[str, str]:
    return {"Authorization": f"{SCHEME} {key}"}


def key_matches(given, key: str) -> bool:
    """``given`` is the key; constant time in its content (only the length can show). Anything not a str is no key."""
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), key.encode())


def authorization_matches(values: list[str], key: str) -> bool:
    """The handshake's Authorization headers: exactly one, ``Api-Key KEY`` (the scheme case-insensitive, as HTTP's are)."""
    if len(values) != 1:
        return False
    scheme, _, given = values[0].strip().partition(" ")
    return scheme.lower() == SCHEME.lower() and key_matches(given.strip(), key)
