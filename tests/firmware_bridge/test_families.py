"""The family registry: every family's package gives the bus, the motor table and the virtual robot what they ask of
it, so a new family is its folder, its tests and one registry line."""

from __future__ import annotations

import importlib

import pytest

from firmware_bridge.families import FAMILIES, families, protocol_for, table_rules_for, virtual_motor_for
from firmware_bridge.motor_protocol import MotorProtocol
from firmware_bridge.motor_table import FAMILY_FIELDS


@pytest.mark.parametrize("family", families())
def test_each_family_package_has_its_parts(family):
    assert isinstance(protocol_for(family), MotorProtocol)
    assert callable(virtual_motor_for(family))
    rules = table_rules_for(family)
    assert rules.MODELS and isinstance(rules.NAME, str) and isinstance(rules.CUSTOM_MODELS, bool)
    for part in ("ids", "motor_limits", "gain_limits", "arbitration_ids"):
        assert callable(getattr(rules, part)), part
    importlib.import_module(f"{FAMILIES[family]}.frames")


def test_each_family_only_field_belongs_to_one_family_and_an_unknown_family_is_named():
    for field, family in FAMILY_FIELDS.items():
        assert field in table_rules_for(family).FIELDS
        assert all(field not in table_rules_for(f).FIELDS for f in families() if f != family)
    with pytest.raises(KeyError, match="unknown motor family 'x'; known: damiao, robstride"):
        table_rules_for("x")
