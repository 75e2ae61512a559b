"""Per-channel interfaces: a table's [channels.NAME] opens each channel with its own python-can interface and device."""

import itertools

import can
import numpy as np
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.errors import MotorSetupError, MotorTableError
from firmware_bridge.motor_table import ChannelSpec, MotorTable
from firmware_bridge.robstride.virtual import VirtualMotorSpec, VirtualRobstride

_names = itertools.count()


def motor(joint: str, channel: str, motor_id: int) -> str:
    return f"""
[[motor]]
joint = "{joint}"
channel = "{channel}"
family = "robstride"
model = "O3"
motor_id = {motor_id}
kp = 18.0
kd = 0.8
lower = -1.0
upper = 1.0
max_velocity = 2.0
limit_spd = 3.0
limit_cur = 5.0
limit_torque = 5.0
"""


def two_channel_table(channels: str, motors: str | None = None) -> MotorTable:
    motors = motors if motors is not None else motor("a1", "a", 1) + motor("a2", "a", 2) + motor("b1", "b", 1)
    return MotorTable.from_toml(channels + motors, source="t.toml")


def test_each_channel_opens_with_its_own_interface_and_device():
    tag = next(_names)
    table = two_channel_table(
        f'[channels.a]\ninterface = "virtual"\ndevice = "chan-test-{tag}-a"\n[channels.b]\ninterface = "virtual"\ndevice = "chan-test-{tag}-b"\n'
    )
    assert table.channel_names == ("a", "b") and table.channel("a") == ChannelSpec("a", "virtual", f"chan-test-{tag}-a")
    arms = {
        ch: VirtualRobstride(
            [VirtualMotorSpec(m.motor_id, m.joint, m.ranges) for m in table.motors if m.channel == ch], f"chan-test-{tag}-{ch}"
        )
        for ch in ("a", "b")
    }
    for arm in arms.values():
        arm.start()
    try:
        # The bus's own interface (socketcan, absent here) is only the default: both channels are virtual.
        with MotorBus(table, "unused", interface="socketcan", period_s=0.01, reply_timeout_s=0.25) as bus:
            assert bus.channels == {"a": ("virtual", f"chan-test-{tag}-a"), "b": ("virtual", f"chan-test-{tag}-b")}
            state = bus.enable()
            np.testing.assert_allclose(state.positions, 0.0, atol=0.01)
            for _ in range(20):
                result = bus.command(np.array([0.1, -0.1, 0.1]))
            assert result.state.positions[0] > 0.03 and result.state.positions[1] < -0.03  # same ids 1 on a and b, kept apart
        assert bus.report.done
        assert {m for arm in arms.values() for m in arm.modes().values()} == {0}  # all disabled (reset mode)
    finally:
        for arm in arms.values():
            arm.stop()


def test_a_channel_that_cannot_open_is_named_with_its_device():
    table = two_channel_table('[channels.a]\ninterface = "robstride_at"\ndevice = "/dev/no-such-adapter"\n[channels.b]\n')
    with pytest.raises(MotorSetupError, match=r"channel 'a' \(/dev/no-such-adapter\) with interface 'robstride_at'"):
        MotorBus(table, "unused", interface="virtual").open()


def test_channel_tables_are_checked():
    with pytest.raises(MotorTableError, match=r"motor\[2\] \(b1\)\.channel: 'b' is not a declared channel; declared: a"):
        two_channel_table('[channels.a]\ninterface = "virtual"\n')
    with pytest.raises(MotorTableError, match=r"channels\.c\.device: no motor uses this channel"):
        two_channel_table("[channels.a]\n[channels.b]\n[channels.c]\n")
    with pytest.raises(MotorTableError, match=r"channels\.b\.device: '/dev/x' is already the device of channel 'a'"):
        two_channel_table('[channels.a]\ndevice = "/dev/x"\n[channels.b]\ndevice = "/dev/x"\n')
    with pytest.raises(MotorTableError, match=r"channels\.a\.interface: must be a non-empty string"):
        two_channel_table("[channels.a]\ninterface = 3\n[channels.b]\n")
    with pytest.raises(MotorTableError, match=r"channels\.a\.baud: unknown field"):
        two_channel_table("[channels.a]\nbaud = 3\n[channels.b]\n")


def test_with_devices_replaces_a_device_and_refuses_unknown_channels():
    table = two_channel_table('[channels.a]\ninterface = "robstride_at"\ndevice = "/dev/a"\n[channels.b]\n')
    moved = table.with_devices({"a": "/dev/ttyUSB3", "b": "vcan1"})
    assert moved.channel("a") == ChannelSpec("a", "robstride_at", "/dev/ttyUSB3") and moved.channel("b").device == "vcan1"
    assert table.channel("a").device == "/dev/a"  # the loaded table is unchanged
    with pytest.raises(MotorTableError, match="no channel 'c' to set the device of; the table's channels: a, b"):
        table.with_devices({"c": "/dev/x"})
    # Tables without [channels] keep working: a motor's channel name is its device, and can be redirected too.
    legacy = two_channel_table("")
    assert legacy.channels == () and legacy.with_devices({"a": "can3"}).channel("a") == ChannelSpec("a", None, "can3")


def test_a_cycle_alternates_channels_so_each_adapters_pacing_overlaps_the_others():
    """Two arms on two adapters: frames go a, b, a (not a, a, b), so the AT adapters' 3 ms gaps run side by side."""
    tag = next(_names)
    table = two_channel_table(
        f'[channels.a]\ninterface = "virtual"\ndevice = "order-{tag}-a"\n[channels.b]\ninterface = "virtual"\ndevice = "order-{tag}-b"\n'
    )
    arms = [
        VirtualRobstride([VirtualMotorSpec(m.motor_id, m.joint, m.ranges) for m in table.motors if m.channel == ch], f"order-{tag}-{ch}")
        for ch in ("a", "b")
    ]
    sniffers = {ch: can.Bus(interface="virtual", channel=f"order-{tag}-{ch}") for ch in ("a", "b")}
    for arm in arms:
        arm.start()
    try:
        with MotorBus(table, "unused", period_s=0.01, reply_timeout_s=0.25) as bus:
            bus.enable()
            for sniffer in sniffers.values():  # forget the start-up traffic
                while sniffer.recv(timeout=0) is not None:
                    pass
            bus.command(np.zeros(3))
            control = []  # (time sent, channel) of each MIT control frame (type 1) of that one cycle
            for ch, sniffer in sniffers.items():
                while (msg := sniffer.recv(timeout=0.05)) is not None:
                    if msg.arbitration_id >> 24 == 1:
                        control.append((msg.timestamp, ch))
        assert [ch for _, ch in sorted(control)] == ["a", "b", "a"]
    finally:
        for sniffer in sniffers.values():
            sniffer.shutdown()
        for arm in arms:
            arm.stop()
