"""Damiao frames against hand-computed vectors, plus round-trip and decoder-fuzz properties."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.damiao.frames import (
    KD_MAX,
    KP_MAX,
    MappingRanges,
    MitCommand,
    MotorState,
    Register,
    RegisterOp,
    SystemCommand,
    decode_feedback,
    decode_mit,
    decode_pos_vel,
    decode_register,
    decode_system,
    encode_feedback,
    encode_mit,
    encode_pos_vel,
    encode_register,
    encode_register_reply,
    encode_system,
    step,
)
from firmware_bridge.errors import ProtocolError

DM4310 = MappingRanges(12.5, 30.0, 10.0)
DM4340 = MappingRanges(12.5, 10.0, 28.0)


# --- hand-computed vectors (u = int((x - lo) / (hi - lo) * (2^N - 1))) ----------------------------------


def test_mit_zero_command_vector():
    # q = int(0.5 * 65535) = 0x7FFF; dq = t = int(0.5 * 4095) = 0x7FF; kp = kd = 0
    frame = encode_mit(0x01, DM4310, MitCommand(0.0, 0.0, 0.0, 0.0, 0.0))
    assert frame.arbitration_id == 0x01
    assert frame.data.hex(" ") == "7f ff 7f f0 00 00 07 ff"


def test_mit_extremes_vector():
    # q = +PMAX -> 0xFFFF; dq = -VMAX -> 0x000; kp = 500 -> 0xFFF; kd = 0 -> 0x000; t = +TMAX -> 0xFFF
    frame = encode_mit(0x0E, DM4340, MitCommand(12.5, -10.0, 500.0, 0.0, 28.0))
    assert frame.arbitration_id == 0x0E
    assert frame.data.hex(" ") == "ff ff 00 0f ff 00 0f ff"


def test_mit_mid_range_vector():
    # q = int(13.5/25 * 65535) = 35388 = 0x8A3C; dq = 0x7FF; kp = int(0.1 * 4095) = 409 = 0x199;
    # kd = int(0.2 * 4095) = 819 = 0x333; t = 0x7FF
    # D2 = dq>>4 = 7F; D3 = (dq&F)<<4 | kp>>8 = F1; D4 = 99; D5 = kd>>4 = 33; D6 = (kd&F)<<4 | t>>8 = 37; D7 = FF
    frame = encode_mit(0x03, DM4310, MitCommand(1.0, 0.0, 50.0, 1.0, 0.0))
    assert frame.data.hex(" ") == "8a 3c 7f f1 99 33 37 ff"


def test_mit_clamps_before_encoding():
    wild = encode_mit(0x02, DM4310, MitCommand(1e9, -1e9, 1e6, -3.0, 1e9))
    edge = encode_mit(0x02, DM4310, MitCommand(12.5, -30.0, KP_MAX, 0.0, 10.0))
    assert wild == edge


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_mit_refuses_non_finite(bad):
    with pytest.raises(ProtocolError, match="finite"):
        encode_mit(0x01, DM4310, MitCommand(bad, 0.0, 0.0, 0.0, 0.0))


def test_feedback_vector():
    # D0 = 0x13: motor id 3, state 1 (enabled); q = 0x8000; dq = 0x800; t = 0x800; MOS 40 C, rotor 45 C
    fb = decode_feedback(bytes.fromhex("13 80 00 80 08 00 28 2d"), DM4310)
    assert fb.motor_id == 3 and fb.state is MotorState.ENABLED
    assert fb.position == pytest.approx(0x8000 * 25 / 65535 - 12.5)
    assert fb.velocity == pytest.approx(0x800 * 60 / 4095 - 30)
    assert fb.torque == pytest.approx(0x800 * 20 / 4095 - 10)
    assert (fb.t_mos, fb.t_rotor) == (40, 45)


def test_feedback_fault_nibble_vector():
    fb = decode_feedback(bytes.fromhex("b5 7f ff 7f f7 ff 50 60"), DM4340)
    assert fb.motor_id == 5 and fb.state is MotorState.MOS_OVERHEAT and fb.state.is_fault


def test_every_state_nibble_is_named():
    names = {
        0x0: "DISABLED",
        0x1: "ENABLED",
        0x8: "OVERVOLTAGE",
        0x9: "UNDERVOLTAGE",
        0xA: "OVERCURRENT",
        0xB: "MOS_OVERHEAT",
        0xC: "ROTOR_OVERHEAT",
        0xD: "COMMUNICATION_LOST",
        0xE: "OVERLOAD",
    }
    assert {s.value: s.name for s in MotorState} == names
    assert [s for s in MotorState if s.is_fault] == [s for s in MotorState if s.value >= 0x8]
    for nibble in set(range(16)) - set(names):
        with pytest.raises(ProtocolError, match=f"0x{nibble:X}"):
            decode_feedback(bytes([nibble << 4 | 1]) + bytes(7), DM4310)


def test_system_frames():
    assert encode_system(0x0E, SystemCommand.ENABLE) == (0x0E, bytes.fromhex("ff ff ff ff ff ff ff fc"))
    assert encode_system(0x01, SystemCommand.DISABLE).data[-1] == 0xFD
    assert encode_system(0x01, SystemCommand.SET_ZERO).data[-1] == 0xFE
    assert encode_system(0x01, SystemCommand.CLEAR_ERROR).data[-1] == 0xFB
    for cmd in SystemCommand:
        assert decode_system(encode_system(0x07, cmd).data) is cmd
    assert decode_system(encode_mit(0x07, DM4310, MitCommand(0, 0, 0, 0, 0)).data) is None


def test_register_frames():
    # [id_lo, id_hi, op, RID, value LE]
    assert encode_register(0x01, RegisterOp.READ, Register.PMAX) == (0x7FF, bytes.fromhex("01 00 33 15 00 00 00 00"))
    assert encode_register(0x02, RegisterOp.WRITE, Register.TIMEOUT, 2000) == (0x7FF, bytes.fromhex("02 00 55 09 d0 07 00 00"))
    assert encode_register(0x0C, RegisterOp.SAVE).data == bytes.fromhex("0c 00 aa 00 00 00 00 00")
    assert encode_register(0x0C, RegisterOp.REFRESH).data == bytes.fromhex("0c 00 cc 00 00 00 00 00")
    reply = encode_register_reply(0x01, RegisterOp.READ, Register.PMAX, 12.5)
    assert reply == bytes.fromhex("01 00 33 15 00 00 48 41")  # 12.5f = 0x41480000
    frame = decode_register(reply)
    assert (frame.motor_id, frame.op, frame.rid, frame.value) == (1, RegisterOp.READ, Register.PMAX, 12.5)
    assert decode_register(encode_register(0x02, RegisterOp.WRITE, Register.TIMEOUT, 2000).data).value == 2000


def test_register_rejects_bad_values():
    with pytest.raises(ProtocolError, match="uint32"):
        encode_register(0x01, RegisterOp.WRITE, Register.TIMEOUT, -1)
    with pytest.raises(ProtocolError, match="float32"):
        encode_register(0x01, RegisterOp.WRITE, Register.PMAX, math.nan)
    with pytest.raises(ProtocolError, match="op 0x42"):
        decode_register(bytes.fromhex("01 00 42 15 00 00 00 00"))


def test_pos_vel_frame():
    frame = encode_pos_vel(0x01, 1.0, 2.0)
    assert frame == (0x101, bytes.fromhex("00 00 80 3f 00 00 00 40"))
    assert decode_pos_vel(frame.data) == (1.0, 2.0)


@pytest.mark.parametrize("length", [0, 7, 9])
def test_wrong_lengths_are_protocol_errors(length):
    for decode in (lambda d: decode_feedback(d, DM4310), lambda d: decode_mit(d, DM4310), decode_register, decode_system):
        with pytest.raises(ProtocolError, match="8 data bytes"):
            decode(bytes(length))


def test_motor_id_range():
    with pytest.raises(ProtocolError, match="0x7FF"):
        encode_system(0x7FF, SystemCommand.ENABLE)
    with pytest.raises(ProtocolError):
        encode_mit(0, DM4310, MitCommand(0, 0, 0, 0, 0))


# --- properties -------------------------------------------------------------------------------------------

ranges_st = st.sampled_from([DM4310, DM4340, MappingRanges(12.5, 45.0, 20.0), MappingRanges(12.5, 50.0, 5.0)])


def within(r: MappingRanges):
    return st.tuples(
        st.floats(-r.pmax, r.pmax), st.floats(-r.vmax, r.vmax), st.floats(0, KP_MAX), st.floats(0, KD_MAX), st.floats(-r.tmax, r.tmax)
    )


@settings(max_examples=300, deadline=None)
@given(data=st.data(), r=ranges_st, motor_id=st.integers(1, 0x7FE))
def test_mit_round_trip_within_one_step(data, r, motor_id):
    q, v, kp, kd, t = data.draw(within(r))
    frame = encode_mit(motor_id, r, MitCommand(q, v, kp, kd, t))
    back = decode_mit(frame.data, r)
    assert frame.arbitration_id == motor_id and len(frame.data) == 8
    assert abs(back.position - q) <= step(-r.pmax, r.pmax, 16)
    assert abs(back.velocity - v) <= step(-r.vmax, r.vmax, 12)
    assert abs(back.kp - kp) <= step(0, KP_MAX, 12)
    assert abs(back.kd - kd) <= step(0, KD_MAX, 12)
    assert abs(back.torque - t) <= step(-r.tmax, r.tmax, 12)
    assert encode_mit(motor_id, r, back) == frame  # decoded values re-encode to the same bytes


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    r=ranges_st,
    motor_id=st.integers(1, 15),
    state=st.sampled_from(list(MotorState)),
    temps=st.tuples(st.integers(0, 255), st.integers(0, 255)),
)
def test_feedback_round_trip_within_one_step(data, r, motor_id, state, temps):
    q, v, _, _, t = data.draw(within(r))
    fb = decode_feedback(encode_feedback(motor_id, state, r, q, v, t, *temps), r)
    assert (fb.motor_id, fb.state, fb.t_mos, fb.t_rotor) == (motor_id, state, *temps)
    assert abs(fb.position - q) <= step(-r.pmax, r.pmax, 16)
    assert abs(fb.velocity - v) <= step(-r.vmax, r.vmax, 12)
    assert abs(fb.torque - t) <= step(-r.tmax, r.tmax, 12)


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=12), r=ranges_st)
def test_decoders_never_raise_anything_but_protocol_errors(data, r):
    for decode in (lambda d: decode_feedback(d, r), lambda d: decode_mit(d, r), decode_register, decode_system, decode_pos_vel):
        try:
            out = decode(data)
        except ProtocolError as err:
            assert str(err)  # a clear message, never empty
            continue
        assert len(data) == 8
        if hasattr(out, "position") and hasattr(out, "state"):  # feedback: every field inside its range
            assert abs(out.position) <= r.pmax and abs(out.velocity) <= r.vmax and abs(out.torque) <= r.tmax
            assert out.state in MotorState
