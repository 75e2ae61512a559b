"""What a RobStride motor's ``[[motor]]`` entry holds beyond the common fields, checked when the motor table is read.

A RobStride motor replies to the host id (``master_id`` may only say so), its 29-bit ids carry its motor id, its
model maps its gains too, and it must be given its motor-side protections (``limit_spd`` rad/s, ``limit_cur`` A,
``limit_torque`` Nm), written and read back at start: fail safe, never left at the factory maxima.
"""

from __future__ import annotations

import math

from firmware_bridge.robstride.frames import HOST_ID, MAX_MOTOR_ID, MODEL_RANGES, RobstrideRanges

NAME = "RobStride"
MODELS: dict[str, RobstrideRanges] = dict(MODEL_RANGES)
CUSTOM_MODELS = False
LIMITS = ("limit_spd", "limit_cur", "limit_torque")  # the motor-side protections, in this order on the wire
FIELDS = LIMITS  # the entry fields only this family takes (master_id is common: a RobStride motor's is the host id)


def ids(where, m: dict) -> tuple[int, int]:
    """(motor_id, master_id): the master id is the host id, whether given or not."""
    motor_id = where.number(m, "motor_id", lo=1, hi=MAX_MOTOR_ID, integer=True)
    if m["master_id"] is not None:
        where.number(m, "master_id", lo=HOST_ID, hi=HOST_ID, integer=True)
    return motor_id, HOST_ID


def motor_limits(where, m: dict, ranges: RobstrideRanges) -> tuple[tuple[str, float], ...]:
    bounds = {"limit_spd": ranges.vmax, "limit_cur": math.inf, "limit_torque": ranges.tmax}
    for field in LIMITS:
        if m[field] is None:
            raise where.fail(field, f"missing (required for a {NAME} motor: the motor-side protection written at start)")
    return tuple((f, where.number(m, f, lo=0, hi=bounds[f], lo_open=True)) for f in LIMITS)


def gain_limits(ranges: RobstrideRanges) -> tuple[float, float]:
    return ranges.kpmax, ranges.kdmax


def arbitration_ids(motor) -> dict[str, list[int]]:
    """The CAN ids a motor takes on its channel: its 29-bit ids carry its motor id; replies all go to the host id."""
    return {"motor_id": [motor.motor_id]}
