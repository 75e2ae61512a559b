"""What a Damiao motor's ``[[motor]]`` entry holds beyond the common fields, checked when the motor table is read.

A Damiao motor has a command id and a feedback (master) id of its own, both 11-bit ids below the register id; its
gains are bounded by the MIT frame's ranges; the table may add models of its own (``[models.NAME]``: pmax, vmax,
tmax). Its POS_VEL and VEL ids are taken too, so no other motor on its channel may use them.
"""

from __future__ import annotations

from firmware_bridge.damiao.frames import KD_MAX, KP_MAX, POS_VEL_BASE, REGISTER_ID, VEL_BASE, MappingRanges

NAME = "Damiao"
# Factory mapping ranges (PMAX rad, VMAX rad/s, TMAX Nm); the bus reads the registers back at start and refuses a
# motor whose registers disagree.
MODELS: dict[str, MappingRanges] = {
    "DM4310": MappingRanges(12.5, 30.0, 10.0),
    "DM4340": MappingRanges(12.5, 10.0, 28.0),
    "DM6006": MappingRanges(12.5, 45.0, 20.0),
    "DM3507": MappingRanges(12.5, 50.0, 5.0),
}
CUSTOM_MODELS = True  # a table's [models.NAME] are Damiao mapping ranges
FIELDS = ("master_id",)  # the entry fields only this family takes


def ids(where, m: dict) -> tuple[int, int]:
    """(motor_id, master_id): both required."""
    motor_id = where.number(m, "motor_id", lo=1, hi=REGISTER_ID - 1, integer=True)
    if m["master_id"] is None:
        raise where.fail("master_id", "missing (required)")
    return motor_id, where.number(m, "master_id", lo=1, hi=REGISTER_ID - 1, integer=True)


def motor_limits(where, m: dict, ranges: MappingRanges) -> tuple[tuple[str, float], ...]:
    return ()  # a Damiao motor keeps no protections of its own beyond its mapping ranges


def gain_limits(ranges: MappingRanges) -> tuple[float, float]:
    return KP_MAX, KD_MAX


def arbitration_ids(motor) -> dict[str, list[int]]:
    """The CAN ids a motor takes on its channel, by the entry field that gives them."""
    return {"motor_id": [motor.motor_id, POS_VEL_BASE + motor.motor_id, VEL_BASE + motor.motor_id], "master_id": [motor.master_id]}
