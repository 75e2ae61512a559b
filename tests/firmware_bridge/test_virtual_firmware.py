"""The virtual motors answer raw frames as Damiao motors do, and every fault can be injected."""

from __future__ import annotations

import itertools
import time

import can
import pytest

from firmware_bridge.damiao.frames import (
    CAN_ERR_BUSOFF,
    TIMEOUT_UNIT_S,
    ControlMode,
    MitCommand,
    MotorState,
    Register,
    RegisterOp,
    SystemCommand,
    decode_feedback,
    decode_register,
    encode_mit,
    encode_pos_vel,
    encode_register,
    encode_system,
)
from firmware_bridge.damiao.virtual import Physics, VirtualFirmware
from firmware_bridge.motor_table import MotorTable

_channels = itertools.count()
TABLE = MotorTable.default()


class Host:
    """A bare python-can bus speaking raw frames to the firmware."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)

    def send(self, frame) -> None:
        self.bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False), timeout=0.5)

    def ask(self, frame, timeout: float = 1.0) -> can.Message | None:
        self.send(frame)
        return self.bus.recv(timeout)

    def feedback(self, joint: str, frame):
        m = TABLE.motor(joint)
        reply = self.ask(frame)
        assert reply is not None, f"{joint} did not answer"
        assert reply.arbitration_id == m.master_id
        return decode_feedback(reply.data, m.ranges)

    def hold(self, joint: str, cmd: MitCommand, seconds: float):
        """Stream one MIT command every 5 ms for ``seconds`` of firmware time; returns the last feedback."""
        m = TABLE.motor(joint)
        end = time.monotonic() + seconds
        fb = None
        while time.monotonic() < end:
            fb = self.feedback(joint, encode_mit(m.motor_id, m.ranges, cmd))
            time.sleep(0.005)
        return fb


@pytest.fixture
def robot():
    channel = f"firmware-test-{next(_channels)}"
    hot = Physics(inertia=0.002, viscous=0.02, coulomb=0.02, rated_torque=1.0, thermal_s=1.0)
    firmware = VirtualFirmware(TABLE, channel, physics={"left_joint6": hot}).start()
    host = Host(channel)
    try:
        yield firmware, host
    finally:
        host.bus.shutdown()
        firmware.stop()


def test_every_motor_answers_on_its_master_id(robot):
    firmware, host = robot
    for m in TABLE.motors:
        fb = host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0, 0, 0, 0, 0)))
        assert fb.motor_id == m.motor_id & 0xF and fb.state is MotorState.DISABLED
        assert fb.position == pytest.approx(m.to_motor(m.rest), abs=1e-3)


def test_registers_read_and_write(robot):
    firmware, host = robot
    for m in TABLE.motors:
        for rid, expected in ((Register.PMAX, m.ranges.pmax), (Register.VMAX, m.ranges.vmax), (Register.TMAX, m.ranges.tmax)):
            reply = host.ask(encode_register(m.motor_id, RegisterOp.READ, rid))
            assert reply.arbitration_id == m.master_id
            frame = decode_register(reply.data)
            assert (frame.motor_id, frame.op, frame.rid) == (m.motor_id, RegisterOp.READ, rid)
            assert frame.value == pytest.approx(expected)
    m = TABLE.motor("right_joint2")
    echo = decode_register(host.ask(encode_register(m.motor_id, RegisterOp.WRITE, Register.TIMEOUT, 1234)).data)
    assert (echo.op, echo.value) == (RegisterOp.WRITE, 1234)
    assert firmware.motor("right_joint2").registers[Register.TIMEOUT] == 1234
    fb = decode_feedback(host.ask(encode_register(m.motor_id, RegisterOp.REFRESH)).data, m.ranges)
    assert fb.motor_id == m.motor_id


def test_mit_law_tracks_a_setpoint(robot):
    firmware, host = robot
    m = TABLE.motor("left_joint4")
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE)).state is MotorState.ENABLED
    fb = host.hold(m.joint, MitCommand(0.6, 0.0, m.kp, m.kd, 0.0), 0.8)
    assert fb.state is MotorState.ENABLED
    assert fb.position == pytest.approx(0.6, abs=0.05)
    assert firmware.positions()["left_joint4"] == pytest.approx(0.6, abs=0.05)


def test_enable_never_applies_a_stale_setpoint(robot):
    firmware, host = robot
    m = TABLE.motor("left_joint1")
    host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(2.0, 0.0, m.kp, m.kd, 0.0)))  # ignored: disabled
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    time.sleep(0.2)
    assert firmware.positions()["left_joint1"] == pytest.approx(m.rest, abs=1e-3)


def test_timeout_register_disables_and_reports_comm_lost(robot):
    firmware, host = robot
    m = TABLE.motor("left_joint5")
    host.ask(encode_register(m.motor_id, RegisterOp.WRITE, Register.TIMEOUT, round(0.02 / TIMEOUT_UNIT_S)))  # 20 ms
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0.0, 0.0, m.kp, m.kd, 0.0)))
    time.sleep(0.1)  # well past the motor's TIMEOUT without a command
    assert firmware.states()["left_joint5"] is MotorState.COMMUNICATION_LOST
    fb = host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0.0, 0.0, m.kp, m.kd, 0.0)))
    assert fb.state is MotorState.COMMUNICATION_LOST
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE)).state is MotorState.COMMUNICATION_LOST
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.CLEAR_ERROR)).state is MotorState.DISABLED


def test_temperature_rises_with_torque_until_overheat(robot):
    firmware, host = robot
    m = TABLE.motor("left_joint6")  # a motor with a fast, hot thermal model
    host.ask(encode_register(m.motor_id, RegisterOp.WRITE, Register.OT_VALUE, 60.0))
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    cool = host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)))
    warm = host.hold(m.joint, MitCommand(0.0, 0.0, 0.0, 0.0, 3.0), 0.3)  # 3x rated torque
    assert warm.t_rotor > cool.t_rotor + 3 and warm.t_mos > cool.t_mos
    end = time.monotonic() + 5.0
    while host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0, 0, 0, 0, 3.0))).state is MotorState.ENABLED:
        assert time.monotonic() < end, "the rotor never overheated"
        time.sleep(0.01)
    assert firmware.states()["left_joint6"] is MotorState.ROTOR_OVERHEAT


def test_pos_vel_mode(robot):
    firmware, host = robot
    m = TABLE.motor("right_joint4")
    host.ask(encode_register(m.motor_id, RegisterOp.WRITE, Register.CTRL_MODE, int(ControlMode.POS_VEL)))
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        host.feedback(m.joint, encode_pos_vel(m.motor_id, 0.4, 2.0))
        time.sleep(0.005)
    assert firmware.positions()["right_joint4"] == pytest.approx(0.4, abs=0.05)


def test_set_zero_shifts_the_reported_frame(robot):
    firmware, host = robot
    m = TABLE.motor("left_joint1")
    firmware.motor("left_joint1").p = 0.7
    assert host.feedback(m.joint, encode_register(m.motor_id, RegisterOp.REFRESH)).position == pytest.approx(0.7, abs=1e-3)
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.SET_ZERO)).position == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("fault", [MotorState.OVERCURRENT, MotorState.MOS_OVERHEAT, MotorState.COMMUNICATION_LOST, MotorState.OVERVOLTAGE])
def test_injected_fault_nibble_latches_until_cleared(robot, fault):
    firmware, host = robot
    m = TABLE.motor("right_gripper")
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    firmware.inject_fault("right_gripper", fault)
    assert host.feedback(m.joint, encode_mit(m.motor_id, m.ranges, MitCommand(0.1, 0, 1, 0.1, 0))).state is fault
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE)).state is fault
    assert host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.CLEAR_ERROR)).state is MotorState.DISABLED
    with pytest.raises(ValueError, match="not a fault"):
        firmware.inject_fault("right_gripper", MotorState.ENABLED)


def test_silent_and_dropped_and_delayed_replies(robot):
    firmware, host = robot
    a, b, c = TABLE.motor("left_joint1"), TABLE.motor("left_joint2"), TABLE.motor("left_joint3")
    firmware.silence("left_joint1")
    firmware.drop_replies(1.0, "left_joint2")
    firmware.delay_replies(1.0, 0.3, ["left_joint3"])
    assert host.ask(encode_register(a.motor_id, RegisterOp.REFRESH), timeout=0.1) is None
    assert host.ask(encode_register(b.motor_id, RegisterOp.REFRESH), timeout=0.1) is None
    assert host.ask(encode_register(c.motor_id, RegisterOp.REFRESH), timeout=0.1) is None  # not yet
    late = host.bus.recv(2.0)
    assert late is not None and late.arbitration_id == c.master_id
    firmware.drop_replies(0.0, "left_joint2")
    assert host.ask(encode_register(b.motor_id, RegisterOp.REFRESH)) is not None


def test_stuck_joint_does_not_move_but_pushes(robot):
    firmware, host = robot
    m = TABLE.motor("right_joint1")
    firmware.stick("right_joint1")
    host.feedback(m.joint, encode_system(m.motor_id, SystemCommand.ENABLE))
    fb = host.hold(m.joint, MitCommand(1.0, 0.0, m.kp, m.kd, 0.0), 0.2)
    assert fb.position == pytest.approx(m.rest, abs=1e-3)
    assert fb.torque == pytest.approx(m.ranges.tmax, rel=0.05)  # kp * 1 rad = 40 Nm, clamped to TMAX


def test_bus_off_sends_an_error_frame_then_goes_quiet(robot):
    firmware, host = robot
    firmware.bus_off()
    err = host.bus.recv(1.0)
    assert err.is_error_frame and err.arbitration_id & CAN_ERR_BUSOFF
    m = TABLE.motors[0]
    assert host.ask(encode_register(m.motor_id, RegisterOp.REFRESH), timeout=0.1) is None


def test_jammed_firmware_makes_host_sends_fail(robot):
    firmware, host = robot
    firmware.jam()
    time.sleep(0.05)
    m = TABLE.motors[0]
    with pytest.raises(can.CanOperationError):
        for _ in range(100):
            host.bus.send(can.Message(arbitration_id=m.motor_id, data=bytes(8), is_extended_id=False), timeout=0.01)
