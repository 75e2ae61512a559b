"""The virtual DIYRobot (firmware_bridge.rehearsal.robot): its RobStride arms over real AT bytes through pty cables,
its Damiao base and lift (diyrobot.toml's chassis block) held still on a virtual bus, in one MotorBus.
"""

from __future__ import annotations

import itertools
import re
import time
from importlib import resources

import numpy as np
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.damiao.frames import MotorState
from firmware_bridge.errors import MotorTableError, SafeStateError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.robot import VirtualRobot
from firmware_bridge.robstride.at_adapter import RobStrideATBus
from firmware_bridge.robstride.frames import MotorMode
from firmware_bridge.watchdog import TripKind

HELD = ("base_left_wheel", "base_back_wheel", "base_right_wheel", "lift")
WHEELS = HELD[:3]
_channels = itertools.count()


def diyrobot_text(with_chassis: bool = True) -> str:
    """The shipped table, its calibration requirement lifted (the virtual motors' zeros are the table's),
    with the chassis block that the file ships commented out uncommented."""
    text = resources.files("firmware_bridge").joinpath("diyrobot.toml").read_text()
    text = re.sub(r"(?m)^\[calibration\]\n(?:\w+ *=.*\n)*", "", text)
    if with_chassis:
        block = re.search(r"(?ms)^# BEGIN chassis\n(.*?)^# END chassis\n", text)
        assert block, "diyrobot.toml lost its commented chassis block"
        text += re.sub(r"(?m)^# ?", "", block.group(1))
    return text


def mixed_table() -> MotorTable:
    return MotorTable.from_toml(diyrobot_text(), source="diyrobot.toml + chassis")


# The motors' own command timeout here: the shipped 100 ms is for a robot computer running the loop alone; on a busy
# test machine a scheduling stall that long during enable drops a motor to reset (a safe trip, but not the one tested).
BUSY_MACHINE_TIMEOUT = "motor_timeout_ms = 400.0"


@pytest.fixture
def robot():
    """The mixed virtual robot and a MotorBus on it (not yet opened); every motor disabled at the end."""
    text = diyrobot_text()
    assert "motor_timeout_ms = 100.0" in text
    table = MotorTable.from_toml(text.replace("motor_timeout_ms = 100.0", BUSY_MACHINE_TIMEOUT), source="diyrobot.toml + chassis")
    virtual = VirtualRobot(table, f"virtual-robot-test-{next(_channels)}").start()
    bus = MotorBus(virtual.table, virtual.channel, interface="virtual", period_s=0.05, reply_timeout_s=0.25)
    try:
        yield virtual, bus
    finally:
        bus.close()
        virtual.stop()
    assert virtual.errors == [], f"the virtual motors broke on frames: {virtual.errors}"


def test_the_chassis_block_lists_the_damiao_base_and_lift_as_held_motors():
    table = mixed_table()
    assert table.policy_joints == table.joints[:14] and table.joints[14:] == HELD
    assert table.channel("chassis").interface == "slcan" and table.channel("chassis").device == "/dev/diyrobot/chassis"
    held = [table.motor(j) for j in HELD]
    assert [(m.family, m.model, m.motor_id, m.master_id, m.role) for m in held] == [
        ("damiao", "DM4310", 0x21 + k, 0x31 + k, "held") for k in range(4)
    ]
    assert [(m.kp, m.kd) for m in held] == [(0.0, 3.0)] * 3 + [(20.0, 0.5)]  # facts section 4: wheels 0/3.0, lift 20/0.5


def test_the_robot_is_repointed_at_cables_and_virtual_buses_never_the_real_devices(robot):
    virtual, _ = robot
    left, right, chassis = (virtual.table.channel(n) for n in ("left", "right", "chassis"))
    assert (left.interface, left.device) == ("robstride_at", virtual.cables["left"].paths[0])
    assert (right.interface, right.device) == ("robstride_at", virtual.cables["right"].paths[0])
    assert left.device.startswith("/dev/pts/") and (chassis.interface, chassis.device) == ("virtual", f"{virtual.channel}-chassis")


def test_arms_move_over_at_bytes_while_the_base_and_lift_are_held_still(robot):
    virtual, bus = robot
    bus.open()
    assert all(isinstance(bus.can_buses[ch], RobStrideATBus) for ch in ("left", "right"))
    q0 = bus.enable().positions
    lift0 = virtual.positions()["lift"]
    target = q0.copy()
    target[3], target[10] = 0.2, -0.2  # left_joint4, right_joint4
    target[14:] = 1.0  # targets for held motors are ignored, whatever they say
    for k in range(1, 21):
        result = bus.command(q0 + (target - q0) * min(1.0, k / 8))
        assert abs(virtual.positions()["lift"] - lift0) < 1e-3
    assert result.state.positions[3] == pytest.approx(0.2, abs=0.05) and result.state.positions[10] == pytest.approx(-0.2, abs=0.05)
    np.testing.assert_array_equal(result.sent[14:], q0[14:])  # the pose measured at enable
    assert dict(result.limited)["lift"] == "held motor: target ignored"
    for wheel in WHEELS:  # the MIT velocity-damping hold: no spring, zero speed, damping
        cmd = virtual.motor(wheel).cmd
        assert cmd.kp == 0.0 and abs(cmd.velocity) < 0.02 and cmd.kd == pytest.approx(3.0, abs=0.01)
    lift = virtual.motor("lift").cmd
    assert lift.kp == pytest.approx(20.0, abs=0.2) and lift.kd == pytest.approx(0.5, abs=0.01) and abs(lift.velocity) < 0.02
    for ch in ("left", "right"):  # every command and reply crossed the pty as 17-byte AT frames
        host_to_motors, motors_to_host = virtual.cables[ch].bytes_carried
        assert host_to_motors >= 17 * 7 * 20 and motors_to_host >= 17 * 7 * 20
        assert bus.can_buses[ch].parser.frames >= 7 * 20 and bus.can_buses[ch].parser.skipped_bytes == 0
    bus.close()
    assert bus.report.parked and bus.report.done and abs(virtual.positions()["lift"] - lift0) < 1e-3
    assert set(virtual.states().values()) == {MotorState.DISABLED} and set(virtual.modes().values()) == {MotorMode.RESET}


def test_a_fault_on_a_held_motor_trips_the_whole_robot_within_two_periods(robot):
    virtual, bus = robot
    bus.open()
    q0 = bus.enable().positions
    for _ in range(3):
        bus.command(q0)
    k = bus.cycle
    virtual.inject_fault("lift", MotorState.OVERCURRENT)
    with pytest.raises(SafeStateError, match=r"lift .*OVERCURRENT") as err:
        for _ in range(10):
            bus.command(q0)
    assert err.value.trip.joint == "lift" and err.value.trip.cycle - k <= 2
    assert bus.report.damped and bus.report.unanswered == ()
    assert virtual.disabled()  # the arms and the base too, not only the motor that faulted


def test_an_unplugged_arm_adapter_trips_the_robot_and_the_rest_is_disabled(robot):
    virtual, bus = robot
    bus.open()
    q0 = bus.enable().positions
    bus.command(q0)
    virtual.cables["left"].close()  # the left arm's USB adapter is pulled out
    with pytest.raises(SafeStateError, match="left") as err:
        for _ in range(5):
            bus.command(q0)
    assert err.value.trip.kind is TripKind.CAN_ERROR
    left = bus.joints[:7]
    assert bus.report.damped and set(bus.report.unanswered) == set(left)  # reported: nothing confirmed their stop
    assert set(virtual.states().values()) == {MotorState.DISABLED}
    modes = virtual.modes()
    assert {modes[j] for j in bus.joints[7:14]} == {MotorMode.RESET}
    deadline = time.monotonic() + 3.0  # the unreachable arm stops itself: its canTimeout (400 ms here) drops it to reset
    while {virtual.modes()[j] for j in left} != {MotorMode.RESET} and time.monotonic() < deadline:
        time.sleep(0.05)
    assert {virtual.modes()[j] for j in left} == {MotorMode.RESET}


def test_a_damiao_motor_on_an_at_channel_is_refused_by_name():
    text = diyrobot_text().replace('joint = "lift"\nrole = "held"\nchannel = "chassis"', 'joint = "lift"\nrole = "held"\nchannel = "left"')
    table = MotorTable.from_toml(text, source="bad.toml")
    with pytest.raises(MotorTableError, match=r"lift \(id 0x24 on left\): a damiao motor cannot be on robstride_at channel 'left'"):
        VirtualRobot(table, "unused")


def test_role_must_be_joint_or_held():
    text = diyrobot_text().replace('joint = "lift"\nrole = "held"', 'joint = "lift"\nrole = "parked"')
    with pytest.raises(MotorTableError, match=r"motor\[17\] \(lift\)\.role: must be one of 'joint', 'held', got 'parked'"):
        MotorTable.from_toml(text, source="bad.toml")
