"""One channel, one physical bus: two channels naming one device are refused when the table and its
``--channel`` overrides are read, naming both, before any port opens; a serial adapter that does not open gets a serial
hint, never a SocketCAN one.

The DIYRobot's two arms hold the same motor ids (1..7, one AT adapter each): with both channels on one adapter, a
target for right_joint1 moves left_joint1's motor."""

from __future__ import annotations

import dataclasses
import itertools
import re
from importlib import resources

import can
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.errors import MotorSetupError, MotorTableError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.serial_cable import SerialCable
from firmware_bridge.robstride.at_adapter import RobStrideATBus

_names = itertools.count()
# The shipped table with the right arm's ids 11..17 renumbered 1..7, as on a robot whose arms were set up alike.
TEXT = re.sub(r"(?m)^motor_id = 1(\d)$", r"motor_id = \1", resources.files("firmware_bridge").joinpath("diyrobot.toml").read_text())
DIYROBOT = MotorTable.from_toml(TEXT, source="diyrobot.toml")


def test_both_arms_hold_the_same_ids_so_their_channels_must_stay_apart():
    left = [m.motor_id for m in DIYROBOT.motors if m.channel == "left"]
    right = [m.motor_id for m in DIYROBOT.motors if m.channel == "right"]
    assert left == right == list(range(1, 8))  # what makes one adapter for both arms dangerous


def test_a_channel_override_onto_another_channels_device_is_refused_naming_both():
    left_device = DIYROBOT.channel("left").device
    with pytest.raises(MotorTableError, match=rf"channels\.right\.device: '{left_device}' is already the device of channel 'left'"):
        DIYROBOT.with_devices({"right": left_device})
    with pytest.raises(MotorTableError, match=r"channels\.right\.device: '/dev/ttyUSB0' is already the device of channel 'left'"):
        DIYROBOT.with_devices({"left": "/dev/ttyUSB0", "right": "/dev/ttyUSB0"})
    # Apart, both overrides are taken.
    moved = DIYROBOT.with_devices({"left": "/dev/ttyUSB0", "right": "/dev/ttyUSB1"})
    assert (moved.channel("left").device, moved.channel("right").device) == ("/dev/ttyUSB0", "/dev/ttyUSB1")


def test_a_link_to_another_channels_device_is_the_same_device(tmp_path):
    """A udev alias (/dev/diyrobot/follower-left) and the tty it points to are one adapter."""
    cable = SerialCable()
    try:
        tty, _ = cable.paths
        alias = tmp_path / "follower-left"
        alias.symlink_to(tty)
        table = DIYROBOT.with_devices({"left": str(alias)})
        with pytest.raises(MotorTableError, match=rf"channels\.right\.device: '{tty}' is already the device of channel 'left' \('{alias}'"):
            table.with_devices({"right": tty})
        # In the table file itself, too.
        text = TEXT.replace('"/dev/diyrobot/follower-left"', f'"{alias}"').replace('"/dev/diyrobot/follower-right"', f'"{tty}"')
        with pytest.raises(MotorTableError, match=r"^t\.toml: channels\.right\.device: .* already the device of channel 'left'"):
            MotorTable.from_toml(text, source="t.toml")
    finally:
        cable.close()


def test_undeclared_channels_are_their_own_devices_and_cannot_be_merged_either():
    motors = "".join(
        f'[[motor]]\njoint = "{j}"\nchannel = "{ch}"\nmotor_id = 1\nmaster_id = 17\nmodel = "DM4310"\n'
        "kp = 10.0\nkd = 0.5\nlower = -1.0\nupper = 1.0\nmax_velocity = 2.0\n"
        for j, ch in (("a1", "can0"), ("b1", "can1"))
    )
    table = MotorTable.from_toml(motors, source="t.toml")  # id 1 on can0 and on can1: two buses, allowed
    with pytest.raises(MotorTableError, match=r"channels\.can1\.device: 'can0' is already the device of channel 'can0'"):
        table.with_devices({"can1": "can0"})


def test_the_bus_refuses_two_channels_on_one_device_before_opening_anything():
    """A table built in code (not read from a file) is checked by the bus itself: nothing is opened."""
    device = f"one-bus-{next(_names)}"
    channels = tuple(dataclasses.replace(DIYROBOT.channel(n), interface="virtual", device=device) for n in ("left", "right"))
    table = dataclasses.replace(DIYROBOT, channels=channels)
    with pytest.raises(MotorTableError, match=rf"channels\.right\.device: '{device}' is already the device of channel 'left'"):
        MotorBus(table, "unused", interface="virtual")


def test_the_robot_channel_may_not_be_one_of_the_tables_channels():
    """Motors without a channel are on the robot channel; named like a table channel, the two would share one bus."""
    motors = tuple(dataclasses.replace(m, channel=None) if m.joint == "left_gripper" else m for m in DIYROBOT.motors)
    table = dataclasses.replace(DIYROBOT, motors=motors)
    with pytest.raises(MotorTableError, match=r"the robot channel 'right' is also a channel of the table, so left_gripper"):
        MotorBus(table, "right", interface="virtual")


def arm_on(device: str) -> MotorTable:
    """The left arm alone, on a robstride_at channel at ``device``."""
    return dataclasses.replace(DIYROBOT, motors=DIYROBOT.motors[:7], channels=(DIYROBOT.channel("left"),)).with_devices({"left": device})


def test_a_serial_adapter_held_by_another_gets_a_serial_hint():
    cable = SerialCable()
    host, _ = cable.paths
    holder = RobStrideATBus(host, drain_quiet_s=0.0, frame_gap_s=0.0)  # another program, or a second channel, has it
    try:
        with pytest.raises(MotorSetupError) as refused:
            MotorBus(arm_on(host), "unused", interface="virtual").open()
    finally:
        holder.shutdown()
        cable.close()
    message = str(refused.value)
    assert re.search(rf"channel 'left' \({host}\) with interface 'robstride_at'.*{host} is already open", message), message
    assert "ip link" not in message and "one adapter serves one arm" in message


def test_a_missing_serial_adapter_gets_a_serial_hint_and_socketcan_keeps_its_own(tmp_path):
    missing = str(tmp_path / "follower-left")
    with pytest.raises(MotorSetupError) as refused:
        MotorBus(arm_on(missing), "unused", interface="virtual").open()
    assert "/dev/serial/by-id" in str(refused.value) and "dialout" in str(refused.value) and "ip link" not in str(refused.value)
    # A serial python-can interface other than the AT adapter: the same serial hint.
    with pytest.raises(MotorSetupError) as refused:
        MotorBus(
            dataclasses.replace(arm_on(missing), channels=(dataclasses.replace(arm_on(missing).channel("left"), interface="slcan"),)), "x"
        ).open()
    assert "/dev/serial/by-id" in str(refused.value) and "ip link" not in str(refused.value)
    # SocketCAN: a network interface, brought up with ip link.
    with pytest.raises((OSError, can.CanError)):  # the precondition: no such interface on this machine
        can.Bus(interface="socketcan", channel="kinrtnosuch0").shutdown()
    socketcan = dataclasses.replace(
        arm_on(missing), channels=(dataclasses.replace(arm_on(missing).channel("left"), interface="socketcan", device="kinrtnosuch0"),)
    )
    with pytest.raises(MotorSetupError, match=r"sudo ip link set kinrtnosuch0 up type can"):
        MotorBus(socketcan, "x").open()
