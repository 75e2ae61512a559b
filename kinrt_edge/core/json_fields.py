"""Fields read from a user's JSON file, each checked for type and range: one ``error`` naming the file, the field,
the value and what was expected. A bool is not a number here (JSON's ``true`` is no horizon), and a float is never
truncated to an integer."""

from __future__ import annotations

import math
import os

from kinrt_edge.core.errors import KinRTError


def _refuse(error: type[KinRTError], source, field: str, value, expected: str) -> KinRTError:
    shown = repr(value)
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    return error(f"{source}: {field} is {shown}; expected {expected}")


def integer(value, *, source: str | os.PathLike, field: str, minimum: int = 1, maximum: int | None = None, error=KinRTError) -> int:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum and (maximum is None or value <= maximum)
    if not ok:
        bound = f"between {minimum} and {maximum}" if maximum is not None else f">= {minimum}"
        raise _refuse(error, source, field, value, f"an integer {bound}")
    return value


def number(value, *, source: str | os.PathLike, field: str, positive: bool = True, error=KinRTError) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and (value > 0 or not positive)
    if not ok:
        raise _refuse(error, source, field, value, "a finite number" + (" > 0" if positive else ""))
    return float(value)


def text(value, *, source: str | os.PathLike, field: str, choices=None, error=KinRTError) -> str:
    if not isinstance(value, str) or (choices is not None and value not in choices):
        raise _refuse(error, source, field, value, f"one of {', '.join(choices)}" if choices is not None else "a string")
    return value


def mapping(value, *, source: str | os.PathLike, field: str, error=KinRTError) -> dict:
    if not isinstance(value, dict):
        raise _refuse(error, source, field, value, "a JSON object")
    return value
