"""The bridge never commands a motor past the range its calibration saw it move through.

Whatever a table or calibration file says about the soft limits, the measured range (motor rad) is the motor's
own fact; here the soft limits are widened behind the calibration's back and the virtual motor's commanded
position, in its own units, must stay inside the range seen."""

from __future__ import annotations

import dataclasses
import itertools
from importlib import resources

import numpy as np
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.calibration import apply_calibration, calibrate
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.robstride.virtual import VirtualMotorSpec, VirtualRobstride

TABLE = MotorTable.load(resources.files("firmware_bridge").joinpath("diyrobot.toml"))
_channels = itertools.count()
OFFSET = 0.25  # the motors' true zeros, off the table's placeholders


def left_arm() -> MotorTable:
    """The left arm on the robot channel (a virtual bus) instead of its AT adapter, with short ramps."""
    motors = tuple(dataclasses.replace(m, channel=None) for m in TABLE.motors[:7])
    bridge = dataclasses.replace(TABLE.bridge, enable_ramp_s=0.05, damping_s=0.05, max_feedback_age_ms=2000.0)
    return dataclasses.replace(TABLE, motors=motors, channels=(), bridge=bridge, motor_timeout_ms=1000.0)


def narrow_sweep(table: MotorTable, joint: str, top: float):
    """Readings of a sweep that took ``joint`` only up to ``top`` (joint rad), every other joint through its range."""
    rest, lo, hi = {}, {}, {}
    for m in table.motors:
        upper = top if m.joint == joint else m.upper
        rest[m.joint] = m.to_motor(m.rest) + OFFSET
        lo[m.joint], hi[m.joint] = sorted((m.to_motor(m.lower) + OFFSET, m.to_motor(upper) + OFFSET))
    return rest, lo, hi


def test_a_setpoint_past_the_measured_range_never_reaches_the_motor():
    table = left_arm()
    rest, lo, hi = narrow_sweep(table, "left_joint3", top=0.6)  # the elbow was swept to 0.6 rad only
    calibrated = apply_calibration(table, calibrate(table, rest, lo, hi))
    assert calibrated.motor("left_joint3").upper == pytest.approx(0.6)
    # However the limits got wider again (an edited table, a stale file): the table's 2.69 rad.
    widened = dataclasses.replace(
        calibrated, motors=tuple(dataclasses.replace(m, upper=TABLE.motor(m.joint).upper) for m in calibrated.motors)
    )
    top = hi["left_joint3"]  # motor rad: the most the motor was seen at
    channel = f"measured-range-{next(_channels)}"
    specs = [VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=rest[m.joint]) for m in table.motors]
    commanded = []
    with VirtualRobstride(specs, channel) as arm:
        with MotorBus(widened, channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25) as bus:
            bus.enable()
            targets = np.array([m.rest for m in table.motors])
            targets[2] = 2.0  # well inside the (widened) soft limits, far past the range seen
            for _ in range(60):
                result = bus.command(targets)
                commanded.append(arm.motor("left_joint3").cmd.position)  # the motor's own setpoint, motor rad
            assert result.sent[2] == pytest.approx(0.6)
            assert any(j == "left_joint3" and "measured" in why for j, why in result.limited), result.limited
            reached = arm.motor("left_joint3").position
        assert bus.report.parked and not arm.errors
    # One MIT position step (16 bits over the O3's +-12.57 rad) is the only slack.
    assert max(commanded) <= top + 5e-4 and reached <= top + 0.02
    assert max(commanded) == pytest.approx(top, abs=5e-4)  # it did go there: the clamp, not a stall
