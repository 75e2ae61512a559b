"""RobStride frames against hand-computed vectors, plus round-trip and decoder-fuzz properties.

Every vector below is written out from the layout, not from the encoder:
id = comm type << 24 | area2 << 8 | target, and a 16-bit field is
u = round((x - lo) / (hi - lo) * 65535) after clamping into [lo, hi].
"""

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.errors import ProtocolError
from firmware_bridge.robstride.frames import (
    HOST_ID,
    MODEL_RANGES,
    PARAMETERS,
    RS02_RANGES,
    CommType,
    FaultWord,
    FeedbackFault,
    MitCommand,
    MotorMode,
    Param,
    ParamType,
    RobstrideRanges,
    RunMode,
    WarningWord,
    active_report_period_s,
    comm_type_of,
    decode_active_report,
    decode_enable,
    decode_fault_report,
    decode_feedback,
    decode_get_id,
    decode_get_id_reply,
    decode_mit,
    decode_read_param,
    decode_read_param_reply,
    decode_set_zero,
    decode_stop,
    decode_write_param,
    encode_active_report,
    encode_enable,
    encode_fault_report,
    encode_feedback,
    encode_get_id,
    encode_get_id_reply,
    encode_mit,
    encode_read_param,
    encode_read_param_reply,
    encode_set_zero,
    encode_stop,
    encode_write_param,
    split_id,
    step,
)

RS02 = RS02_RANGES
SMALL = RobstrideRanges(pmax=12.57, vmax=50.0, tmax=6.0, kpmax=500.0, kdmax=5.0)
BIG = RobstrideRanges(pmax=12.57, vmax=15.0, tmax=120.0, kpmax=5000.0, kdmax=100.0)
ZEROS = bytes(8)


def hexs(data: bytes) -> str:
    return data.hex(" ")


# --- the model table and the named constants --------------------------------------------------------------


def test_o3_ranges_are_the_facts_file_ranges():
    # P +-12.5 rad, V +-44 rad/s, T +-17 Nm, KP 0-500, KD 0-5 (facts file, section 2)
    assert MODEL_RANGES["O3"] == RobstrideRanges(12.5, 44.0, 17.0, 500.0, 5.0)
    assert MODEL_RANGES["RS02"] == MODEL_RANGES["O3"]
    assert HOST_ID == 0xFD


def test_every_feedback_fault_bit_is_named_and_the_six_fill_the_field():
    assert {f.name: f.value for f in FeedbackFault} == {
        "UNDERVOLTAGE": 0x01,
        "OVERCURRENT": 0x02,
        "OVER_TEMPERATURE": 0x04,
        "MAGNETIC_ENCODER": 0x08,
        "STALL_OVERLOAD": 0x10,
        "UNCALIBRATED": 0x20,
    }
    assert sum(f.value for f in FeedbackFault) == 0x3F
    assert {m.name: m.value for m in MotorMode} == {"RESET": 0, "CALIBRATION": 1, "MOTOR": 2}
    assert RunMode.MOTION == 0


def test_fault_word_bits_and_parameter_indices():
    assert {f.name: f.value for f in FaultWord} == {
        "MOTOR_OVER_TEMPERATURE": 1 << 0,
        "DRIVER_CHIP": 1 << 1,
        "UNDERVOLTAGE": 1 << 2,
        "OVERVOLTAGE": 1 << 3,
        "PHASE_B_OVERCURRENT": 1 << 4,
        "PHASE_C_OVERCURRENT": 1 << 5,
        "ENCODER_UNCALIBRATED": 1 << 7,
        "HARDWARE_ID": 1 << 8,
        "POSITION_INIT": 1 << 9,
        "STALL_OVERLOAD": 1 << 14,
        "PHASE_A_OVERCURRENT": 1 << 16,
    }
    assert WarningWord.MOTOR_OVER_TEMPERATURE == 1
    assert (Param.RUN_MODE, Param.LIMIT_TORQUE, Param.LIMIT_SPD, Param.LIMIT_CUR) == (0x7005, 0x700B, 0x7017, 0x7018)
    assert PARAMETERS[Param.RUN_MODE].type is ParamType.U8 and PARAMETERS[Param.LIMIT_TORQUE].type is ParamType.F32
    assert set(PARAMETERS) == set(Param)
    assert not PARAMETERS[Param.VBUS].writable and PARAMETERS[Param.LIMIT_CUR].writable
    assert [active_report_period_s(n) for n in (1, 2, 3)] == pytest.approx([0.010, 0.015, 0.020])


# --- hand-computed vectors, host -> motor -----------------------------------------------------------------


def test_get_id_request_vector():
    # type 0 | area2 = host 0x00FD | target = motor 0x01
    frame = encode_get_id(0x01)
    assert (frame.arbitration_id, hexs(frame.data)) == (0x0000FD01, hexs(ZEROS))
    request = decode_get_id(0x0000FD01, ZEROS)
    assert (request.comm_type, request.motor_id, request.host_id) == (CommType.GET_ID, 0x01, 0xFD)


def test_mit_zero_command_vector():
    # torque 0 Nm -> round(0.5 * 65535) = 32768 = 0x8000 in area2: 0x01 << 24 | 0x8000 << 8 | 0x05
    # position 0 -> 0x8000, velocity 0 -> 0x8000, kp 0 -> 0x0000, kd 0 -> 0x0000 (big-endian)
    frame = encode_mit(0x05, RS02, MitCommand(0.0, 0.0, 0.0, 0.0, 0.0))
    assert frame.arbitration_id == 0x01800005
    assert hexs(frame.data) == "80 00 80 00 00 00 00 00"


def test_mit_extremes_vector():
    # +PMAX -> 0xFFFF; -VMAX -> 0x0000; kp 500 -> 0xFFFF; kd 0 -> 0x0000; torque -TMAX -> 0x0000 in area2
    frame = encode_mit(0x07, RS02, MitCommand(12.5, -44.0, 500.0, 0.0, -17.0))
    assert frame.arbitration_id == 0x01000007
    assert hexs(frame.data) == "ff ff 00 00 ff ff 00 00"


def test_mit_mid_range_vector():
    # position 1.0:  13.5 / 25 * 65535 = 35388.9 -> 35389 = 0x8A3D
    # velocity 11:   55 / 88 * 65535 = 40959.375 -> 40959 = 0x9FFF
    # kp 100:        0.2 * 65535 = 13107 = 0x3333;  kd 1.0: 0.2 * 65535 = 0x3333
    # torque 8.5:    25.5 / 34 * 65535 = 49151.25 -> 49151 = 0xBFFF -> id 0x01 << 24 | 0xBFFF << 8 | 0x03
    frame = encode_mit(0x03, RS02, MitCommand(1.0, 11.0, 100.0, 1.0, 8.5))
    assert frame.arbitration_id == 0x01BFFF03
    assert hexs(frame.data) == "8a 3d 9f ff 33 33 33 33"
    back = decode_mit(0x01BFFF03, bytes.fromhex("8a 3d 9f ff 33 33 33 33"), RS02, motor_id=3)
    assert back.motor_id == 3
    assert back.command.position == pytest.approx(35389 * 25 / 65535 - 12.5)
    assert back.command.torque == pytest.approx(49151 * 34 / 65535 - 17)
    assert back.command.kp == pytest.approx(100.0) and back.command.kd == pytest.approx(1.0)


def test_mit_clamps_before_encoding():
    wild = encode_mit(0x02, RS02, MitCommand(1e9, -1e9, 1e6, -3.0, 1e9))
    edge = encode_mit(0x02, RS02, MitCommand(12.5, -44.0, 500.0, 0.0, 17.0))
    assert wild == edge


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_mit_refuses_non_finite(bad):
    for cmd in (MitCommand(bad, 0, 0, 0, 0), MitCommand(0, 0, 0, 0, bad), MitCommand(0, 0, bad, 0, 0)):
        with pytest.raises(ProtocolError, match="finite"):
            encode_mit(0x01, RS02, cmd)


def test_enable_stop_and_set_zero_vectors():
    assert encode_enable(0x11) == (0x0300FD11, ZEROS)  # type 3, 8 zero bytes
    assert encode_stop(0x01) == (0x0400FD01, ZEROS)
    assert encode_stop(0x01, clear_faults=True) == (0x0400FD01, bytes.fromhex("01 00 00 00 00 00 00 00"))
    assert encode_set_zero(0x02) == (0x0600FD02, bytes.fromhex("01 00 00 00 00 00 00 00"))
    assert decode_enable(0x0300FD11, ZEROS, motor_id=0x11).host_id == 0xFD
    assert decode_stop(0x0400FD01, bytes.fromhex("01 00 00 00 00 00 00 00")).clear_faults
    assert not decode_stop(0x0400FD01, ZEROS).clear_faults
    assert decode_set_zero(0x0600FD02, bytes.fromhex("01 00 00 00 00 00 00 00")).motor_id == 2
    with pytest.raises(ProtocolError, match="not a stop"):
        decode_stop(0x0400FD01, bytes.fromhex("00 c4 00 00 00 00 00 00"))  # the version read shares type 4
    with pytest.raises(ProtocolError, match="data\\[0\\] = 1"):
        decode_set_zero(0x0600FD02, ZEROS)


def test_parameter_read_request_vector():
    # type 0x11, data = idx_lo idx_hi 00 00 00 00 00 00
    frame = encode_read_param(0x01, Param.RUN_MODE)
    assert (frame.arbitration_id, hexs(frame.data)) == (0x1100FD01, "05 70 00 00 00 00 00 00")
    assert decode_read_param(0x1100FD01, bytes.fromhex("05 70 00 00 00 00 00 00")).index == 0x7005


def test_parameter_write_vectors():
    # type 0x12, data = idx (LE u16), 00 00, value LE at data[4:8]
    assert encode_write_param(0x01, Param.RUN_MODE, RunMode.MOTION) == (0x1200FD01, bytes.fromhex("05 70 00 00 00 00 00 00"))
    assert encode_write_param(0x01, Param.RUN_MODE, 5).data == bytes.fromhex("05 70 00 00 05 00 00 00")  # u8
    assert encode_write_param(0x01, Param.LIMIT_SPD, 2.0).data == bytes.fromhex("17 70 00 00 00 00 00 40")  # 2.0f = 0x40000000
    assert encode_write_param(0x01, Param.LIMIT_CUR, 5.5).data == bytes.fromhex("18 70 00 00 00 00 b0 40")  # 5.5f = 0x40B00000
    assert encode_write_param(0x01, Param.LIMIT_TORQUE, 10.0).data == bytes.fromhex("0b 70 00 00 00 00 20 41")
    assert encode_write_param(0x01, Param.CAN_TIMEOUT, 20000).data == bytes.fromhex("28 70 00 00 20 4e 00 00")  # u32 0x4E20
    assert encode_write_param(0x01, Param.EPSCAN_TIME, 3).data == bytes.fromhex("26 70 00 00 03 00 00 00")  # u16
    assert encode_write_param(0x01, Param.ROTATION, -2).data == bytes.fromhex("1d 70 00 00 fe ff 00 00")  # i16
    write = decode_write_param(0x1200FD07, bytes.fromhex("18 70 00 00 00 00 b0 40"), motor_id=7)
    assert (write.motor_id, write.host_id, write.index, write.value) == (7, 0xFD, Param.LIMIT_CUR, 5.5)


def test_parameter_write_refuses_what_no_parameter_holds():
    with pytest.raises(ProtocolError, match="not in the RobStride parameter table"):
        encode_write_param(0x01, 0x7777, 1.0)
    with pytest.raises(ProtocolError, match="finite float32"):
        encode_write_param(0x01, Param.LIMIT_TORQUE, math.nan)
    with pytest.raises(ProtocolError, match="overflows"):
        encode_write_param(0x01, Param.LIMIT_TORQUE, 1e39)
    with pytest.raises(ProtocolError, match="does not fit"):
        encode_write_param(0x01, Param.RUN_MODE, 256)
    with pytest.raises(ProtocolError, match="integer"):
        encode_write_param(0x01, Param.RUN_MODE, 0.5)
    with pytest.raises(ProtocolError, match="non-finite"):
        decode_write_param(0x1200FD01, bytes.fromhex("0b 70 00 00 00 00 c0 7f"))  # NaN limit_torque
    with pytest.raises(ProtocolError, match="not in the RobStride parameter table"):
        decode_write_param(0x1200FD01, bytes.fromhex("77 77 00 00 00 00 00 00"))


def test_active_report_vectors():
    # type 0x18, data 01 02 03 04 05 06 on/off 08
    assert encode_active_report(0x01, True) == (0x1800FD01, bytes.fromhex("01 02 03 04 05 06 01 08"))
    assert encode_active_report(0x01, False).data == bytes.fromhex("01 02 03 04 05 06 00 08")
    assert decode_active_report(0x1800FD01, bytes.fromhex("01 02 03 04 05 06 01 08")).enabled
    assert not decode_active_report(0x1800FD01, bytes.fromhex("01 02 03 04 05 06 00 00")).enabled
    with pytest.raises(ProtocolError, match="active-report"):
        decode_active_report(0x1800FD01, bytes.fromhex("01 02 03 04 05 07 01 08"))


# --- hand-computed vectors, motor -> host -----------------------------------------------------------------


def test_get_id_reply_vector():
    # type 0 | area2 = motor 0x000B | target 0xFE, data = the 64-bit MCU uid
    uid = bytes.fromhex("01 02 03 04 05 06 07 08")
    assert encode_get_id_reply(0x0B, uid) == (0x00000BFE, uid)
    reply = decode_get_id_reply(0x00000BFE, uid, motor_id=0x0B)
    assert (reply.motor_id, reply.uid) == (0x0B, uid)
    with pytest.raises(ProtocolError, match="0xFE"):
        decode_get_id_reply(0x00000BFD, uid)
    with pytest.raises(ProtocolError, match="reply"):
        decode_get_id(0x00000BFE, uid)  # a reply is not a request


def test_feedback_encode_vector():
    # area2 = mode 2 << 14 | fault 0x04 << 8 | motor 0x0C = 0x840C; target = host 0xFD
    # p = v = t = 0 -> 0x8000 each; 36.6 degC -> 366 = 0x016E
    frame = encode_feedback(
        0x0C,
        RS02,
        mode=MotorMode.MOTOR,
        faults=FeedbackFault.OVER_TEMPERATURE,
        position=0.0,
        velocity=0.0,
        torque=0.0,
        temperature=36.6,
    )
    assert frame.arbitration_id == 0x02840CFD
    assert hexs(frame.data) == "80 00 80 00 80 00 01 6e"


def test_feedback_decode_vector():
    # area2 = 0xBF01: mode 2, all six fault bits, motor 1; data +PMAX, -VMAX, 0xC000, 500 counts = 50.0 degC
    fb = decode_feedback(0x02BF01FD, bytes.fromhex("ff ff 00 00 c0 00 01 f4"), RS02, motor_id=1)
    assert (fb.motor_id, fb.host_id, fb.mode) == (1, 0xFD, MotorMode.MOTOR)
    assert fb.faults == FeedbackFault(0x3F) and FeedbackFault.UNCALIBRATED in fb.faults
    assert (fb.position, fb.velocity) == (12.5, -44.0)
    assert fb.torque == pytest.approx(0xC000 * 34 / 65535 - 17)
    assert fb.temperature == pytest.approx(50.0)
    idle = decode_feedback(0x020001FD, bytes.fromhex("80 00 80 00 80 00 00 fa"), RS02)
    assert idle.mode is MotorMode.RESET and not idle.faults and idle.temperature == pytest.approx(25.0)
    with pytest.raises(ProtocolError, match="mode 3"):
        decode_feedback(0x02C001FD, ZEROS, RS02)  # bits 22-23 = 3 is no documented mode
    with pytest.raises(ProtocolError, match="expected 0x02"):
        decode_feedback(0x020001FD, ZEROS, RS02, motor_id=2)


def test_parameter_read_reply_vectors():
    # The manual's own example: loc_kp (0x701E) = 30.0f = 0x41F00000 from motor 0x7F to host 0xFD.
    assert encode_read_param_reply(0x7F, Param.LOC_KP, 30.0) == (0x11007FFD, bytes.fromhex("1e 70 00 00 00 00 f0 41"))
    assert encode_read_param_reply(0x02, Param.LIMIT_TORQUE, 10.0) == (0x110002FD, bytes.fromhex("0b 70 00 00 00 00 20 41"))
    assert encode_read_param_reply(0x01, Param.RUN_MODE, 0) == (0x110001FD, bytes.fromhex("05 70 00 00 00 00 00 00"))
    # A failed read: status 1 in area2's high byte (0x0102), no value.
    assert encode_read_param_reply(0x02, 0x7777, None) == (0x110102FD, bytes.fromhex("77 77 00 00 00 00 00 00"))
    reply = decode_read_param_reply(0x11007FFD, bytes.fromhex("1e 70 00 00 00 00 f0 41"), motor_id=0x7F)
    assert (reply.motor_id, reply.host_id, reply.index, reply.ok, reply.value) == (0x7F, 0xFD, 0x701E, True, 30.0)
    failed = decode_read_param_reply(0x110102FD, bytes.fromhex("77 77 00 00 00 00 00 00"))
    assert (failed.ok, failed.index, failed.value) == (False, 0x7777, None)
    with pytest.raises(ProtocolError, match="status"):
        decode_read_param_reply(0x110202FD, bytes.fromhex("05 70 00 00 00 00 00 00"))


def test_fault_report_vectors():
    # type 0x15 | area2 = motor 0x0005 | target = host 0xFD; fault word, warning word (LE u32)
    frame = encode_fault_report(0x05, FaultWord.OVERVOLTAGE | FaultWord.DRIVER_CHIP, WarningWord.MOTOR_OVER_TEMPERATURE)
    assert (frame.arbitration_id, hexs(frame.data)) == (0x150005FD, "0a 00 00 00 01 00 00 00")
    assert encode_fault_report(0x05, FaultWord.STALL_OVERLOAD).data == bytes.fromhex("00 40 00 00 00 00 00 00")
    assert encode_fault_report(0x05, FaultWord.PHASE_A_OVERCURRENT).data == bytes.fromhex("00 00 01 00 00 00 00 00")
    report = decode_fault_report(0x150005FD, bytes.fromhex("80 00 00 00 00 00 00 00"), motor_id=5)
    assert report.faults == FaultWord.ENCODER_UNCALIBRATED and not report.warnings


# --- what every decoder refuses ---------------------------------------------------------------------------


@pytest.mark.parametrize("length", [0, 7, 9])
def test_wrong_lengths_are_protocol_errors(length):
    cases = [
        (decode_feedback, 0x020001FD, (RS02,)),
        (decode_mit, 0x01800001, (RS02,)),
        (decode_enable, 0x0300FD01, ()),
        (decode_read_param_reply, 0x110001FD, ()),
        (decode_fault_report, 0x150001FD, ()),
        (decode_active_report, 0x1800FD01, ()),
    ]
    for decode, arbitration_id, extra in cases:
        with pytest.raises(ProtocolError, match="8 data bytes"):
            decode(arbitration_id, bytes(length), *extra)


def test_wrong_type_and_wrong_ids_are_protocol_errors():
    with pytest.raises(ProtocolError, match="comm type 0x02"):
        decode_feedback(0x0300FD01, ZEROS, RS02)  # an enable is not feedback
    with pytest.raises(ProtocolError, match="29-bit"):
        split_id(0x20000000)
    with pytest.raises(ProtocolError, match="29-bit"):
        comm_type_of(-1)
    with pytest.raises(ProtocolError, match="0x1F is not"):
        comm_type_of(0x1F000000)
    with pytest.raises(ProtocolError, match="outside 0x00..0x7F"):
        encode_enable(0x80)
    with pytest.raises(ProtocolError, match="outside 0x00..0x7F"):
        decode_enable(0x0300FD80, ZEROS)  # target 0x80 is no motor id
    with pytest.raises(ProtocolError, match="expected 0x05"):
        decode_mit(0x01800004, ZEROS, RS02, motor_id=5)
    assert comm_type_of(0x1800FD01) is CommType.ACTIVE_REPORT


# --- properties -------------------------------------------------------------------------------------------

ranges_st = st.sampled_from([RS02, SMALL, BIG])
motor_ids = st.integers(0, 0x7F)
host_ids = st.integers(0, 0xFF)


def within(r: RobstrideRanges):
    return st.tuples(
        st.floats(-r.pmax, r.pmax),
        st.floats(-r.vmax, r.vmax),
        st.floats(0, r.kpmax),
        st.floats(0, r.kdmax),
        st.floats(-r.tmax, r.tmax),
    )


@settings(max_examples=300, deadline=None)
@given(data=st.data(), r=ranges_st, motor_id=motor_ids)
def test_mit_round_trip_within_one_step(data, r, motor_id):
    q, v, kp, kd, t = data.draw(within(r))
    frame = encode_mit(motor_id, r, MitCommand(q, v, kp, kd, t))
    back = decode_mit(*frame, r, motor_id=motor_id)
    assert split_id(frame.arbitration_id).target == motor_id and len(frame.data) == 8
    c = back.command
    assert abs(c.position - q) <= step(-r.pmax, r.pmax)
    assert abs(c.velocity - v) <= step(-r.vmax, r.vmax)
    assert abs(c.kp - kp) <= step(0, r.kpmax) and abs(c.kd - kd) <= step(0, r.kdmax)
    assert abs(c.torque - t) <= step(-r.tmax, r.tmax)
    assert encode_mit(motor_id, r, c) == frame  # decoded values re-encode to the same bytes


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    r=ranges_st,
    motor_id=motor_ids,
    host_id=host_ids,
    mode=st.sampled_from(list(MotorMode)),
    faults=st.integers(0, 0x3F),
    temperature=st.floats(0.0, 6553.5),
)
def test_feedback_round_trip_within_one_step(data, r, motor_id, host_id, mode, faults, temperature):
    q, v, _, _, t = data.draw(within(r))
    fields = dict(mode=mode, faults=FeedbackFault(faults), position=q, velocity=v, torque=t, temperature=temperature)
    frame = encode_feedback(motor_id, r, host_id=host_id, **fields)
    fb = decode_feedback(*frame, r, motor_id=motor_id)
    assert (fb.motor_id, fb.host_id, fb.mode, fb.faults) == (motor_id, host_id, mode, faults)
    assert abs(fb.position - q) <= step(-r.pmax, r.pmax)
    assert abs(fb.velocity - v) <= step(-r.vmax, r.vmax)
    assert abs(fb.torque - t) <= step(-r.tmax, r.tmax)
    assert abs(fb.temperature - temperature) <= 0.1
    again = encode_feedback(
        motor_id,
        r,
        host_id=host_id,
        mode=fb.mode,
        faults=fb.faults,
        position=fb.position,
        velocity=fb.velocity,
        torque=fb.torque,
        temperature=fb.temperature,
    )
    assert again == frame


@settings(max_examples=200, deadline=None)
@given(motor_id=motor_ids, host_id=host_ids, flag=st.booleans(), index=st.integers(0, 0xFFFF))
def test_request_round_trips(motor_id, host_id, flag, index):
    assert decode_get_id(*encode_get_id(motor_id, host_id), motor_id=motor_id).host_id == host_id
    assert decode_enable(*encode_enable(motor_id, host_id), motor_id=motor_id).host_id == host_id
    assert decode_set_zero(*encode_set_zero(motor_id, host_id), motor_id=motor_id).host_id == host_id
    stop = decode_stop(*encode_stop(motor_id, flag, host_id), motor_id=motor_id)
    assert (stop.host_id, stop.clear_faults) == (host_id, flag)
    report = decode_active_report(*encode_active_report(motor_id, flag, host_id), motor_id=motor_id)
    assert (report.host_id, report.enabled) == (host_id, flag)
    read = decode_read_param(*encode_read_param(motor_id, index, host_id), motor_id=motor_id)
    assert (read.motor_id, read.host_id, read.index) == (motor_id, host_id, index)
    uid = struct.pack("<Q", index * 0x1_0001_0001 + motor_id)
    assert decode_get_id_reply(*encode_get_id_reply(motor_id, uid), motor_id=motor_id).uid == uid


def param_values(index: Param):
    kind = PARAMETERS[index].type
    if kind is ParamType.F32:
        return st.floats(width=32, allow_nan=False, allow_infinity=False)
    bits, signed = {ParamType.U8: (8, False), ParamType.U16: (16, False), ParamType.I16: (16, True), ParamType.U32: (32, False)}[kind]
    return st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else st.integers(0, (1 << bits) - 1)


@settings(max_examples=400, deadline=None)
@given(data=st.data(), index=st.sampled_from(list(Param)), motor_id=motor_ids, host_id=host_ids)
def test_parameter_round_trips_are_exact(data, index, motor_id, host_id):
    value = data.draw(param_values(index))
    write = decode_write_param(*encode_write_param(motor_id, index, value, host_id), motor_id=motor_id)
    assert (write.motor_id, write.host_id, write.index, write.value) == (motor_id, host_id, index, value)
    reply = decode_read_param_reply(*encode_read_param_reply(motor_id, index, value, host_id), motor_id=motor_id)
    assert (reply.motor_id, reply.host_id, reply.index, reply.ok, reply.value) == (motor_id, host_id, index, True, value)
    failed = decode_read_param_reply(*encode_read_param_reply(motor_id, index, None, host_id))
    assert (failed.ok, failed.value) == (False, None)


@settings(max_examples=200, deadline=None)
@given(motor_id=motor_ids, host_id=host_ids, faults=st.integers(0, 0xFFFFFFFF), warnings=st.integers(0, 0xFFFFFFFF))
def test_fault_report_round_trip_keeps_every_bit(motor_id, host_id, faults, warnings):
    report = decode_fault_report(*encode_fault_report(motor_id, FaultWord(faults), WarningWord(warnings), host_id), motor_id=motor_id)
    assert (report.motor_id, report.host_id, int(report.faults), int(report.warnings)) == (motor_id, host_id, faults, warnings)


def build_id(kind, area2, target):
    return kind << 24 | area2 << 8 | target


arbitrary_ids = st.one_of(
    st.integers(-(1 << 40), 1 << 40),
    st.builds(build_id, st.sampled_from([*CommType, 0x05, 0x1F]), st.integers(0, 0xFFFF), st.integers(0, 0xFF)),
)


@settings(max_examples=1500, deadline=None)
@given(arbitration_id=arbitrary_ids, data=st.binary(min_size=0, max_size=12), r=ranges_st, expect=st.none() | motor_ids)
def test_decoders_never_raise_anything_but_protocol_errors(arbitration_id, data, r, expect):
    decoders = [
        lambda: decode_feedback(arbitration_id, data, r, motor_id=expect),
        lambda: decode_mit(arbitration_id, data, r, motor_id=expect),
        lambda: decode_get_id(arbitration_id, data, motor_id=expect),
        lambda: decode_get_id_reply(arbitration_id, data, motor_id=expect),
        lambda: decode_enable(arbitration_id, data, motor_id=expect),
        lambda: decode_stop(arbitration_id, data, motor_id=expect),
        lambda: decode_set_zero(arbitration_id, data, motor_id=expect),
        lambda: decode_read_param(arbitration_id, data, motor_id=expect),
        lambda: decode_read_param_reply(arbitration_id, data, motor_id=expect),
        lambda: decode_write_param(arbitration_id, data, motor_id=expect),
        lambda: decode_active_report(arbitration_id, data, motor_id=expect),
        lambda: decode_fault_report(arbitration_id, data, motor_id=expect),
        lambda: comm_type_of(arbitration_id),
    ]
    for decode in decoders:
        try:
            out = decode()
        except ProtocolError as err:
            assert str(err)  # a clear message, never empty
            continue
        if isinstance(out, CommType):
            continue
        assert len(data) == 8 and 0 <= arbitration_id <= 0x1FFFFFFF
        assert 0 <= out.motor_id <= 0x7F and (expect is None or out.motor_id == expect)
        if hasattr(out, "mode"):  # feedback: every field inside its range
            assert abs(out.position) <= r.pmax and abs(out.velocity) <= r.vmax and abs(out.torque) <= r.tmax
            assert out.mode in MotorMode and 0 <= out.temperature <= 6553.5
        if getattr(out, "value", None) is not None:
            assert math.isfinite(out.value)
