"""The virtual RobStride motors answer raw frames over a python-can bus as the firmware does, and every fault can be injected."""

from __future__ import annotations

import itertools
import time

import can
import pytest

from firmware_bridge.robstride.frames import (
    RS02_RANGES,
    CommType,
    FaultWord,
    FeedbackFault,
    MitCommand,
    MotorMode,
    Param,
    RunMode,
    WarningWord,
    decode_fault_report,
    decode_feedback,
    decode_get_id_reply,
    decode_read_param_reply,
    encode_active_report,
    encode_enable,
    encode_get_id,
    encode_mit,
    encode_read_param,
    encode_set_zero,
    encode_stop,
    encode_write_param,
    split_id,
    step,
)
from firmware_bridge.robstride.virtual import FAULT_WORD_FOR, JointPhysics, VirtualMotorSpec, VirtualRobstride

_channels = itertools.count()
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_pitch", "wrist_flex", "wrist_roll", "gripper")
SPECS = [VirtualMotorSpec(motor_id=i + 1, name=f"left_{j}", position=0.1 * i) for i, j in enumerate(JOINTS)]
R = RS02_RANGES


def replier(msg: can.Message) -> int:
    """The motor id a motor's frame carries: area 2's low byte (a get-id reply: all of area 2)."""
    return split_id(msg.arbitration_id).area2 & 0xFF


class Host:
    """A bare python-can bus speaking raw RobStride frames to the firmware."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)

    def close(self) -> None:
        self.bus.shutdown()

    def send(self, frame) -> None:
        self.bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=True), timeout=0.5)

    def drain(self) -> None:
        while self.bus.recv(0) is not None:
            pass

    def recv(self, kind: CommType, motor_id: int, timeout: float = 1.0) -> can.Message | None:
        """The next frame of ``kind`` from ``motor_id`` within ``timeout``, skipping every other frame."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and msg.is_extended_id and split_id(msg.arbitration_id).comm_type == kind and replier(msg) == motor_id:
                return msg
        return None

    def ask(self, frame, kind: CommType = CommType.FEEDBACK, timeout: float = 1.0) -> can.Message | None:
        self.drain()
        self.send(frame)
        return self.recv(kind, split_id(frame.arbitration_id).target, timeout)

    def feedback(self, frame):
        reply = self.ask(frame)
        motor_id = split_id(frame.arbitration_id).target
        assert reply is not None, f"motor {motor_id} did not answer"
        return decode_feedback(reply.arbitration_id, reply.data, R, motor_id=motor_id)

    def read(self, motor_id: int, index: int):
        reply = self.ask(encode_read_param(motor_id, index), CommType.READ_PARAM)
        assert reply is not None, f"motor {motor_id} did not answer the read of 0x{index:04X}"
        return decode_read_param_reply(reply.arbitration_id, reply.data, motor_id=motor_id)

    def write(self, motor_id: int, index: int, value):
        return self.feedback(encode_write_param(motor_id, index, value))

    def hold(self, motor_id: int, cmd: MitCommand, seconds: float) -> list:
        """Stream one MIT command every 5 ms for ``seconds``; every feedback frame it drew."""
        end, out = time.monotonic() + seconds, []
        while time.monotonic() < end:
            out.append(self.feedback(encode_mit(motor_id, R, cmd)))
            time.sleep(0.005)
        return out

    def count(self, kind: CommType, motor_id: int, seconds: float) -> int:
        end, n = time.monotonic() + seconds, 0
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            n += msg is not None and split_id(msg.arbitration_id).comm_type == kind and replier(msg) == motor_id
        return n


def serve(specs=SPECS, **options):
    channel = f"robstride-test-{next(_channels)}"
    return VirtualRobstride(specs, channel, **options).start(), Host(channel)


@pytest.fixture
def robot():
    firmware, host = serve()
    try:
        yield firmware, host
    finally:
        host.close()
        firmware.stop()
    assert firmware.errors == [], f"the virtual firmware broke on frames: {firmware.errors}"


# --- every frame type answered --------------------------------------------------------------------------


def test_get_id_answers_with_the_uid_on_target_fe(robot):
    _, host = robot
    for spec in SPECS:
        reply = host.ask(encode_get_id(spec.motor_id), CommType.GET_ID)
        assert reply is not None and reply.arbitration_id == spec.motor_id << 8 | 0xFE
        device = decode_get_id_reply(reply.arbitration_id, reply.data, motor_id=spec.motor_id)
        assert device.uid == b"RS" + bytes(5) + bytes([spec.motor_id])


def test_enable_and_stop_switch_the_mode_and_feedback_reports_the_joint(robot):
    _, host = robot
    spec = SPECS[3]
    fb = host.feedback(encode_stop(spec.motor_id))
    assert (fb.mode, fb.faults, fb.host_id) == (MotorMode.RESET, FeedbackFault(0), 0xFD)
    assert fb.position == pytest.approx(spec.position, abs=step(-R.pmax, R.pmax))
    assert fb.temperature == pytest.approx(25.0, abs=0.1) and fb.torque == pytest.approx(0.0, abs=step(-R.tmax, R.tmax))
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.MOTOR
    assert host.feedback(encode_stop(spec.motor_id)).mode is MotorMode.RESET


def test_replies_go_to_the_host_id_of_the_last_request(robot):
    _, host = robot
    assert host.feedback(encode_enable(2, host_id=0xAA)).host_id == 0xAA
    assert host.feedback(encode_mit(2, R, MitCommand(0.1, 0, 0, 0, 0))).host_id == 0xAA  # MIT frames name no host


def test_mit_tracks_a_setpoint_through_the_first_order_joint(robot):
    firmware, host = robot
    host.feedback(encode_enable(1))
    fb = host.hold(1, MitCommand(0.5, 0.0, 20.0, 1.0, 0.0), 0.6)[-1]
    assert fb.mode is MotorMode.MOTOR and fb.position == pytest.approx(0.5, abs=0.02)
    assert firmware.positions()["left_shoulder_pan"] == pytest.approx(0.5, abs=0.02)
    # Velocity tracking: kp 0, kd 1, v_set 1 rad/s settles at kd / (kd + viscous) * 1 rad/s.
    fb = host.hold(1, MitCommand(0.0, 1.0, 0.0, 1.0, 0.0), 0.3)[-1]
    assert fb.velocity == pytest.approx(1.0 / 1.05, abs=0.02)


def test_mit_is_ignored_unless_enabled_and_enable_never_applies_a_stale_setpoint(robot):
    firmware, host = robot
    spec = SPECS[2]
    host.feedback(encode_mit(spec.motor_id, R, MitCommand(2.0, 0.0, 50.0, 1.0, 0.0)))  # disabled: ignored
    host.feedback(encode_enable(spec.motor_id))
    time.sleep(0.2)
    assert firmware.positions()[spec.label] == pytest.approx(spec.position, abs=1e-3)


def test_run_mode_is_written_read_back_and_only_motion_mode_obeys_mit(robot):
    firmware, host = robot
    spec = SPECS[1]
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.MOTION
    host.write(spec.motor_id, Param.RUN_MODE, RunMode.VELOCITY)
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.VELOCITY
    host.feedback(encode_enable(spec.motor_id))
    fb = host.hold(spec.motor_id, MitCommand(1.0, 0.0, 50.0, 1.0, 0.0), 0.1)[-1]
    assert fb.torque == pytest.approx(0.0, abs=step(-R.tmax, R.tmax)) and firmware.positions()[spec.label] == pytest.approx(spec.position)
    host.write(spec.motor_id, Param.RUN_MODE, RunMode.MOTION)  # refused while running (stop first)
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.VELOCITY
    host.feedback(encode_stop(spec.motor_id))
    host.write(spec.motor_id, Param.RUN_MODE, RunMode.MOTION)
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.MOTION
    host.write(spec.motor_id, Param.RUN_MODE, 9)  # no such mode: kept
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.MOTION


def test_live_read_only_and_unknown_parameters(robot):
    _, host = robot
    spec = SPECS[4]
    assert host.read(spec.motor_id, Param.VBUS).value == pytest.approx(48.0)
    assert host.read(spec.motor_id, Param.MECH_POS).value == pytest.approx(spec.position, abs=1e-6)
    host.write(spec.motor_id, Param.VBUS, 12.0)  # read-only: answered, not stored
    assert host.read(spec.motor_id, Param.VBUS).value == pytest.approx(48.0)
    missing = host.read(spec.motor_id, 0x7777)
    assert (missing.ok, missing.index, missing.value) == (False, 0x7777, None)
    for index, value in ((Param.CAN_TIMEOUT, 20000), (Param.EPSCAN_TIME, 4), (Param.LOC_KP, 30.0), (Param.ROTATION, -3)):
        host.write(spec.motor_id, index, value)
        assert host.read(spec.motor_id, index).value == value


# --- limits: written, read back, enforced ------------------------------------------------------------------


def test_torque_limit_is_read_back_and_clamps_the_mit_torque(robot):
    _, host = robot
    spec = SPECS[0]
    assert host.read(spec.motor_id, Param.LIMIT_TORQUE).value == pytest.approx(R.tmax)
    host.write(spec.motor_id, Param.LIMIT_TORQUE, 2.0)
    assert host.read(spec.motor_id, Param.LIMIT_TORQUE).value == 2.0
    host.write(spec.motor_id, Param.LIMIT_TORQUE, 30.0)  # beyond the model's 17 Nm: refused, 2.0 kept
    host.write(spec.motor_id, Param.LIMIT_TORQUE, -1.0)
    assert host.read(spec.motor_id, Param.LIMIT_TORQUE).value == 2.0
    host.feedback(encode_enable(spec.motor_id))
    frames = host.hold(spec.motor_id, MitCommand(3.0, 0.0, 50.0, 0.0, 0.0), 0.1)  # wants ~150 Nm
    assert max(abs(f.torque) for f in frames) <= 2.0 + step(-R.tmax, R.tmax)
    assert frames[-1].torque == pytest.approx(2.0, abs=step(-R.tmax, R.tmax))


def test_current_limit_clamps_the_torque_through_the_torque_constant(robot):
    _, host = robot
    spec = SPECS[5]
    host.write(spec.motor_id, Param.LIMIT_CUR, 1.0)  # A
    assert host.read(spec.motor_id, Param.LIMIT_CUR).value == 1.0
    host.write(spec.motor_id, Param.LIMIT_CUR, 100.0)  # beyond 23 A: refused
    assert host.read(spec.motor_id, Param.LIMIT_CUR).value == 1.0
    host.feedback(encode_enable(spec.motor_id))
    frames = host.hold(spec.motor_id, MitCommand(-3.0, 0.0, 0.0, 0.0, -10.0), 0.05)
    kt = JointPhysics().torque_constant
    assert frames[-1].torque == pytest.approx(-kt * 1.0, abs=step(-R.tmax, R.tmax))
    assert host.read(spec.motor_id, Param.IQF).value == pytest.approx(-1.0, abs=1e-3)  # A


def test_speed_limit_clamps_the_joint_velocity(robot):
    firmware, host = robot
    spec = SPECS[6]
    host.write(spec.motor_id, Param.LIMIT_SPD, 0.5)  # rad/s
    assert host.read(spec.motor_id, Param.LIMIT_SPD).value == 0.5
    host.feedback(encode_enable(spec.motor_id))
    start = time.monotonic()
    frames = host.hold(spec.motor_id, MitCommand(spec.position + 2.0, 0.0, 50.0, 0.5, 0.0), 0.3)
    elapsed = time.monotonic() - start
    assert max(abs(f.velocity) for f in frames) <= 0.5 + step(-R.vmax, R.vmax)
    assert frames[-1].velocity == pytest.approx(0.5, abs=step(-R.vmax, R.vmax))
    moved = firmware.positions()[spec.label] - spec.position
    assert 0.5 * (elapsed - 0.05) <= moved <= 0.5 * (elapsed + 0.05)


# --- set zero, reporting, watchdog -----------------------------------------------------------------------


def test_set_zero_shifts_the_frame_and_an_enabled_joint_stays_put(robot):
    firmware, host = robot
    spec = SPECS[3]  # at 0.3 rad
    assert host.feedback(encode_set_zero(spec.motor_id)).position == pytest.approx(0.0, abs=step(-R.pmax, R.pmax))
    host.feedback(encode_enable(spec.motor_id))
    host.hold(spec.motor_id, MitCommand(0.4, 0.0, 20.0, 1.0, 0.0), 0.5)
    assert host.feedback(encode_set_zero(spec.motor_id)).position == pytest.approx(0.0, abs=step(-R.pmax, R.pmax))
    time.sleep(0.2)  # the held target moved to the new zero: no jump back
    assert firmware.positions()[spec.label] == pytest.approx(0.0, abs=0.01)
    assert firmware.motor(spec.motor_id).p == pytest.approx(0.7, abs=0.02)  # shaft angle, before any zero


def test_active_reporting_switches_on_and_off_at_the_epscan_period(robot):
    _, host = robot
    spec = SPECS[0]
    assert host.feedback(encode_active_report(spec.motor_id, True)).mode is MotorMode.RESET
    assert 12 <= host.count(CommType.FEEDBACK, spec.motor_id, 0.2) <= 24  # every 10 ms, unasked
    host.write(spec.motor_id, Param.EPSCAN_TIME, 3)  # 10 + 2 x 5 = 20 ms
    host.drain()
    assert 6 <= host.count(CommType.FEEDBACK, spec.motor_id, 0.2) <= 13
    host.feedback(encode_active_report(spec.motor_id, False))
    assert host.count(CommType.FEEDBACK, spec.motor_id, 0.1) == 0


def test_can_timeout_drops_a_silent_host_to_reset_mode(robot):
    firmware, host = robot
    spec = SPECS[4]
    host.write(spec.motor_id, Param.CAN_TIMEOUT, 1000)  # 1000 / 20000 counts per s = 50 ms
    host.feedback(encode_enable(spec.motor_id))
    host.feedback(encode_mit(spec.motor_id, R, MitCommand(spec.position, 0.0, 10.0, 0.5, 0.0)))
    time.sleep(0.15)
    assert firmware.modes()[spec.label] is MotorMode.RESET
    fb = host.feedback(encode_mit(spec.motor_id, R, MitCommand(spec.position, 0.0, 10.0, 0.5, 0.0)))
    assert (fb.mode, fb.faults) == (MotorMode.RESET, FeedbackFault(0))  # reset mode, no fault bit
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.MOTOR


# --- fault injection --------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault", list(FeedbackFault))
def test_each_fault_bit_latches_shows_in_feedback_and_fault_frames_until_cleared(robot, fault):
    firmware, host = robot
    spec = SPECS[1]
    host.feedback(encode_enable(spec.motor_id))
    host.drain()
    firmware.inject_fault(spec.motor_id, fault)
    report = host.recv(CommType.FAULT_REPORT, spec.motor_id)
    assert report is not None, "no 0x15 fault frame"
    decoded = decode_fault_report(report.arbitration_id, report.data, motor_id=spec.motor_id)
    assert (decoded.faults, decoded.host_id) == (FAULT_WORD_FOR[fault], 0xFD)
    fb = host.feedback(encode_mit(spec.motor_id, R, MitCommand(1.0, 0.0, 50.0, 1.0, 0.0)))
    assert (fb.faults, fb.mode) == (fault, MotorMode.RESET)  # the fault disabled the motor
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.RESET  # refused while latched
    assert host.feedback(encode_stop(spec.motor_id)).faults == fault  # a plain stop keeps it
    cleared = host.feedback(encode_stop(spec.motor_id, clear_faults=True))
    assert (cleared.faults, cleared.mode) == (FeedbackFault(0), MotorMode.RESET)
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.MOTOR
    assert firmware.positions()[spec.label] == pytest.approx(spec.position, abs=1e-3)


def test_fault_word_only_faults_and_warnings_show_in_fault_frames(robot):
    firmware, host = robot
    spec = SPECS[2]
    host.feedback(encode_enable(spec.motor_id))
    host.drain()
    firmware.warn(spec.motor_id)  # a warning alone: reported, the motor keeps running
    msg = host.recv(CommType.FAULT_REPORT, spec.motor_id)
    warned = decode_fault_report(msg.arbitration_id, msg.data, motor_id=spec.motor_id)
    assert (warned.faults, warned.warnings) == (FaultWord(0), WarningWord.MOTOR_OVER_TEMPERATURE)
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.MOTOR
    firmware.inject_fault(spec.motor_id, word=FaultWord.OVERVOLTAGE | FaultWord.DRIVER_CHIP)  # no feedback bit for these
    msg = host.recv(CommType.FAULT_REPORT, spec.motor_id)
    report = decode_fault_report(msg.arbitration_id, msg.data)
    assert report.faults == FaultWord.OVERVOLTAGE | FaultWord.DRIVER_CHIP
    assert report.warnings == WarningWord.MOTOR_OVER_TEMPERATURE
    fb = host.feedback(encode_enable(spec.motor_id))
    assert (fb.mode, fb.faults) == (MotorMode.RESET, FeedbackFault(0))
    assert host.feedback(encode_stop(spec.motor_id, clear_faults=True)).mode is MotorMode.RESET
    assert host.feedback(encode_enable(spec.motor_id)).mode is MotorMode.MOTOR
    with pytest.raises(ValueError, match="at least one fault bit"):
        firmware.inject_fault(spec.motor_id)


def test_over_temperature_latches_from_the_thermal_model():
    hot = JointPhysics(rated_torque=1.0, thermal_s=0.5, fault_temperature_c=40.0)  # heats 55 K per Nm^2 in ~0.5 s
    firmware, host = serve([VirtualMotorSpec(motor_id=9, physics=hot)])
    push = encode_mit(9, R, MitCommand(0.0, 0.0, 0.0, 0.0, 2.0))  # 2 Nm feed-forward
    try:
        first = host.feedback(encode_enable(9))
        feedback, reports = [], []
        end = time.monotonic() + 3.0
        while not reports and time.monotonic() < end:  # every frame is kept: the 0x15 report comes unasked
            host.send(push)
            while (msg := host.bus.recv(0.01)) is not None:
                kind = split_id(msg.arbitration_id).comm_type
                if kind == CommType.FEEDBACK:
                    feedback.append(decode_feedback(msg.arbitration_id, msg.data, R))
                elif kind == CommType.FAULT_REPORT:
                    reports.append(decode_fault_report(msg.arbitration_id, msg.data, motor_id=9))
        assert reports, "the winding never overheated"
        assert reports[0].faults == FaultWord.MOTOR_OVER_TEMPERATURE
        assert max(f.temperature for f in feedback) > first.temperature + 10
        fb = host.feedback(push)
        assert (fb.mode, fb.faults) == (MotorMode.RESET, FeedbackFault.OVER_TEMPERATURE)
    finally:
        host.close()
        firmware.stop()
    assert firmware.errors == []


def test_silent_motor_answers_nothing_and_reports_nothing(robot):
    firmware, host = robot
    spec = SPECS[5]
    host.feedback(encode_active_report(spec.motor_id, True))
    firmware.silence(spec.motor_id)
    host.drain()
    assert host.ask(encode_get_id(spec.motor_id), CommType.GET_ID, timeout=0.1) is None
    assert host.ask(encode_enable(spec.motor_id), timeout=0.1) is None
    assert host.ask(encode_read_param(spec.motor_id, Param.RUN_MODE), CommType.READ_PARAM, timeout=0.1) is None
    assert host.count(CommType.FEEDBACK, spec.motor_id, 0.05) == 0
    firmware.silence(spec.motor_id, False)
    assert host.feedback(encode_stop(spec.motor_id)).motor_id == spec.motor_id


def test_a_motor_that_resets_its_mode_leaves_motion_mode_until_restored(robot):
    firmware, host = robot
    spec = SPECS[6]
    host.feedback(encode_enable(spec.motor_id))
    host.hold(spec.motor_id, MitCommand(spec.position, 0.0, 20.0, 1.0, 0.0), 0.05)
    firmware.reset_mode(spec.motor_id)
    fb = host.feedback(encode_mit(spec.motor_id, R, MitCommand(spec.position + 1.0, 0.0, 50.0, 1.0, 0.0)))
    assert (fb.mode, fb.faults) == (MotorMode.RESET, FeedbackFault(0))
    assert host.read(spec.motor_id, Param.RUN_MODE).value == RunMode.POSITION_PP  # the host's online check sees it
    host.feedback(encode_enable(spec.motor_id))  # enabled, but not in motion mode: MIT does nothing
    host.hold(spec.motor_id, MitCommand(spec.position + 1.0, 0.0, 50.0, 1.0, 0.0), 0.1)
    assert firmware.positions()[spec.label] == pytest.approx(spec.position, abs=1e-3)
    host.feedback(encode_stop(spec.motor_id))
    host.write(spec.motor_id, Param.RUN_MODE, RunMode.MOTION)
    host.feedback(encode_enable(spec.motor_id))
    fb = host.hold(spec.motor_id, MitCommand(spec.position + 0.2, 0.0, 20.0, 1.0, 0.0), 0.5)[-1]
    assert fb.position == pytest.approx(spec.position + 0.2, abs=0.02)


def test_dropped_and_delayed_replies(robot):
    firmware, host = robot
    a, b = SPECS[0].motor_id, SPECS[1].motor_id
    firmware.drop_replies(1.0, a)
    firmware.delay_replies(1.0, 0.3, [b])
    assert host.ask(encode_enable(a), timeout=0.1) is None
    assert host.ask(encode_enable(b), timeout=0.1) is None  # not yet ...
    late = host.recv(CommType.FEEDBACK, b, timeout=2.0)  # ... but it comes
    assert late is not None and decode_feedback(late.arbitration_id, late.data, R).mode is MotorMode.MOTOR
    firmware.drop_replies(0.0, a)
    firmware.delay_replies(0.0, 0.0)
    assert host.ask(encode_enable(a)) is not None


def test_bad_frames_are_ignored_and_break_nothing(robot):
    firmware, host = robot
    junk = [
        can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False),  # a Damiao frame on the same wire
        can.Message(arbitration_id=0x0300FD01, data=bytes(3), is_extended_id=True),  # short
        can.Message(arbitration_id=0x0400FD01, data=bytes.fromhex("00 c4 00 00 00 00 00 00"), is_extended_id=True),
        can.Message(arbitration_id=0x1200FD01, data=bytes.fromhex("77 77 00 00 00 00 00 00"), is_extended_id=True),
        can.Message(arbitration_id=0x1F00FD01, data=bytes(8), is_extended_id=True),  # no such type
        can.Message(arbitration_id=0x0300FD01, is_extended_id=True, is_remote_frame=True),
    ]
    host.drain()
    for msg in junk:
        host.bus.send(msg, timeout=0.5)
    assert host.recv(CommType.FEEDBACK, 1, timeout=0.1) is None
    assert host.feedback(encode_enable(1)).mode is MotorMode.MOTOR


# --- lifecycle -----------------------------------------------------------------------------------------------


def test_serves_any_given_bus_and_leaves_it_to_its_owner():
    channel = f"robstride-test-{next(_channels)}"
    motor_side = can.Bus(interface="virtual", channel=channel)
    host = Host(channel)
    try:
        with VirtualRobstride([VirtualMotorSpec(motor_id=11), VirtualMotorSpec(motor_id=17)], bus=motor_side) as firmware:
            assert host.ask(encode_get_id(17), CommType.GET_ID) is not None
            assert host.feedback(encode_enable(11)).mode is MotorMode.MOTOR
        motor_side.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=True))  # still open
        firmware.stop()  # twice is harmless
        assert firmware.errors == []
    finally:
        host.close()
        motor_side.shutdown()


def test_constructor_refuses_bad_setups():
    with pytest.raises(ValueError, match="not both"):
        VirtualRobstride(SPECS, "x", bus=object())
    with pytest.raises(ValueError, match="not both"):
        VirtualRobstride(SPECS)
    with pytest.raises(ValueError, match="unique"):
        VirtualRobstride([VirtualMotorSpec(1), VirtualMotorSpec(1)], "x")
    with pytest.raises(ValueError, match="0..127"):
        VirtualRobstride([VirtualMotorSpec(200)], "x")
