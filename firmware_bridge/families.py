"""The motor families: one line each, mapping a table's ``family`` to the package that speaks it.

A family's package holds ``frames`` (its CAN frames, pure functions), ``protocol`` (its
``MotorProtocol`` as ``PROTOCOL``), ``table_rules`` (its models and what its ``[[motor]]``
entries hold beyond the common fields) and ``virtual`` (its simulated motor, ``virtual_motor``,
which plugs into ``firmware_bridge.rehearsal.server``). The bus asks ``protocol_for``, the motor
table ``table_rules_for``, the virtual robot ``virtual_motor_for``. Each is imported on first use, so the production
path never loads a simulator. Adding a family = its package, its tests, one line here.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from firmware_bridge.motor_protocol import MotorProtocol

FAMILIES: dict[str, str] = {
    "damiao": "firmware_bridge.damiao",
    "robstride": "firmware_bridge.robstride",
}


def families() -> tuple[str, ...]:
    return tuple(FAMILIES)


def _module(family: str, part: str) -> ModuleType:
    if family not in FAMILIES:
        raise KeyError(f"unknown motor family {family!r}; known: {', '.join(FAMILIES)}")
    return importlib.import_module(f"{FAMILIES[family]}.{part}")


def protocol_for(family: str) -> MotorProtocol:
    """The family's ``MotorProtocol``."""
    return _module(family, "protocol").PROTOCOL


def table_rules_for(family: str) -> ModuleType:
    """The family's ``table_rules`` module (MODELS, CUSTOM_MODELS, FIELDS, ids, motor_limits, gain_limits,
    arbitration_ids)."""
    return _module(family, "table_rules")


def virtual_motor_for(family: str):
    """The family's ``virtual_motor(joint_motor, motor_position, now, rate_hz)`` factory (rehearsal and tests only)."""
    return _module(family, "virtual").virtual_motor
