"""The DIYRobot's left arm through the AT framing: MotorBus on ``robstride_at`` -> pty -> virtual RobStride O3s.

Two real pseudo-terminals joined by a byte relay (``firmware_bridge.rehearsal.serial_cable``) stand in for
the CH340 adapter and its cable: the bridge opens one slave path as the arm's device (as it opens
/dev/diyrobot/follower-left), and a VirtualRobstride serves the motors on a RobStrideATBus
opened on the other. Every frame crosses as AT bytes both ways; no mocks.
"""

from __future__ import annotations

import dataclasses
import re
from importlib import resources

from firmware_bridge.bus import MotorBus
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.serial_cable import SerialCable
from firmware_bridge.robstride.at_adapter import RobStrideATBus
from firmware_bridge.robstride.frames import MotorMode
from firmware_bridge.robstride.virtual import VirtualMotorSpec, VirtualRobstride


def test_left_arm_enables_moves_and_parks_over_at_frames():
    text = resources.files("firmware_bridge").joinpath("diyrobot.toml").read_text()
    # Its zero offsets are placeholders here as on the virtual motors: lift the calibration requirement.
    full = MotorTable.from_toml(re.sub(r"(?m)^\[calibration\]\n(?:\w+ *=.*\n)*", "", text), source="diyrobot.toml")
    cable = SerialCable()
    host_path, adapter_path = cable.paths
    # The shipped left arm only, its device moved onto the cable (what --channel left=PATH does).
    left = dataclasses.replace(full, motors=full.motors[:7], channels=(full.channel("left"),)).with_devices({"left": host_path})
    assert left.joints == full.joints[:7] and left.channel("left").interface == "robstride_at"
    served = RobStrideATBus(adapter_path, drain_quiet_s=0.01, frame_gap_s=0.0)
    arm = VirtualRobstride([VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(m.rest)) for m in left.motors], bus=served)
    arm.start()
    try:
        with MotorBus(left, "unused", interface="virtual", period_s=0.05, reply_timeout_s=0.25) as bus:
            assert bus.channels == {"left": ("robstride_at", host_path)}
            q0 = bus.enable().positions
            target = q0.copy()
            target[3] = 0.2  # left_joint4 (wrist_pitch)
            for k in range(1, 31):
                result = bus.command(q0 + (target - q0) * min(1.0, k / 10))
            assert abs(result.state.positions[3] - 0.2) < 0.05 and bus.trip is None
        assert bus.report.parked and bus.report.done
        assert set(arm.modes().values()) == {MotorMode.RESET}  # every motor disabled through the AT link
        assert not arm.errors
        sent, received = cable.bytes_carried
        assert sent >= 17 * bus.frames_sent and received >= 17 * 7 and cable.dropped_bytes == 0  # 17 AT bytes per frame
    finally:
        arm.stop()
        served.shutdown()
        cable.close()
