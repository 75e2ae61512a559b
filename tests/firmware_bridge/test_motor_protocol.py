"""The motor-protocol interface: each adapter sends exactly its protocol module's bytes, for every operation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge.damiao import frames as dm
from firmware_bridge.damiao.protocol import PROTOCOL as DAMIAO
from firmware_bridge.damiao.protocol import status_of
from firmware_bridge.errors import ProtocolError
from firmware_bridge.families import families, protocol_for
from firmware_bridge.motor_protocol import MotorProtocol, StepKind
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.robstride import frames as rs
from firmware_bridge.robstride.protocol import PROTOCOL as ROBSTRIDE
from firmware_bridge.robstride.protocol import status_of as rs_status_of

TABLE = MotorTable.default()
MOTORS = TABLE.motors
finite = st.floats(-1e3, 1e3, allow_nan=False)


def test_every_motor_of_the_shipped_table_is_damiao():
    assert {m.family for m in MOTORS} == {"damiao"}
    assert isinstance(DAMIAO, MotorProtocol) and protocol_for("damiao") is DAMIAO and "damiao" in families()
    with pytest.raises(KeyError, match="unknown motor family 'canopen'"):
        protocol_for("canopen")


@given(m=st.sampled_from(MOTORS), q=finite, v=finite, kp=st.floats(-10, 600), kd=st.floats(-1, 6), t=finite)
def test_mit_frames_are_byte_identical(m, q, v, kp, kd, t):
    assert DAMIAO.mit(m, q, v, kp, kd, t) == dm.encode_mit(m.motor_id, m.ranges, dm.MitCommand(q, v, kp, kd, t))


@pytest.mark.parametrize("m", MOTORS, ids=lambda m: m.joint)
def test_system_and_state_frames_are_byte_identical(m):
    for op, cmd in (
        (DAMIAO.enable, dm.SystemCommand.ENABLE),
        (DAMIAO.disable, dm.SystemCommand.DISABLE),
        (DAMIAO.clear_faults, dm.SystemCommand.CLEAR_ERROR),
        (DAMIAO.set_zero, dm.SystemCommand.SET_ZERO),
    ):
        assert op(m) == dm.encode_system(m.motor_id, cmd)
    assert DAMIAO.request_state(m) == dm.encode_register(m.motor_id, dm.RegisterOp.REFRESH)
    assert not DAMIAO.extended_ids and DAMIAO.reply_key(m) == m.master_id
    assert DAMIAO.sender(m.master_id, False) == m.master_id and DAMIAO.sender(m.master_id, True) is None


@given(m=st.sampled_from(MOTORS), rid=st.sampled_from(list(dm.Register)), x=st.floats(-1e6, 1e6), u=st.integers(0, 2**32 - 1))
def test_parameter_frames_are_byte_identical(m, rid, x, u):
    value = u if rid in dm.INTEGER_REGISTERS else x
    assert DAMIAO.read_param(m, rid) == dm.encode_register(m.motor_id, dm.RegisterOp.READ, rid)
    assert DAMIAO.write_param(m, rid, value) == dm.encode_register(m.motor_id, dm.RegisterOp.WRITE, rid, value)
    for op, write in ((dm.RegisterOp.READ, False), (dm.RegisterOp.WRITE, True)):
        got = DAMIAO.param_reply(m, m.master_id, dm.encode_register_reply(m.motor_id, op, rid, value), rid, write)
        expected = dm.decode_register(dm.encode_register_reply(m.motor_id, op, rid, value)).value
        assert got == expected or (math.isnan(got) and math.isnan(expected))
        # Not this reply: another op, another register, another motor.
        assert DAMIAO.param_reply(m, m.master_id, dm.encode_register_reply(m.motor_id, op, rid, value), rid, not write) is None
        other = dm.Register.PMAX if rid != dm.Register.PMAX else dm.Register.VMAX
        assert DAMIAO.param_reply(m, m.master_id, dm.encode_register_reply(m.motor_id, op, other, 1), rid, write) is None
        assert DAMIAO.param_reply(m, m.master_id, dm.encode_register_reply(m.motor_id + 1, op, rid, value), rid, write) is None


@given(
    m=st.sampled_from(MOTORS),
    state=st.sampled_from(list(dm.MotorState)),
    q=finite,
    v=finite,
    t=finite,
    temp=st.integers(0, 255),
)
def test_feedback_decodes_as_protocol_does_with_every_fault_named(m, state, q, v, t, temp):
    data = dm.encode_feedback(m.motor_id, state, m.ranges, q, v, t, 30, temp)
    ref = dm.decode_feedback(data, m.ranges)
    fb = DAMIAO.feedback(m, m.master_id, data)
    assert (fb.motor_id, fb.position, fb.velocity, fb.torque, fb.temperature) == (
        ref.motor_id,
        ref.position,
        ref.velocity,
        ref.torque,
        ref.t_rotor,
    )
    assert fb.status == status_of(state) and fb.status.code == state
    assert fb.status.enabled == (state is dm.MotorState.ENABLED)
    assert fb.status.faults == ({state.name} if state.is_fault else set())


def test_feedback_naming_another_motor_does_not_decode():
    m = MOTORS[0]
    data = dm.encode_feedback(m.motor_id + 1, dm.MotorState.ENABLED, m.ranges, 0, 0, 0, 30, 30)
    with pytest.raises(ProtocolError, match="names motor"):
        DAMIAO.feedback(m, m.master_id, data)


def test_setup_reads_the_mapping_registers_sets_timeout_and_mit_mode():
    m = MOTORS[0]
    steps = DAMIAO.setup(m, TABLE)
    assert [(s.kind, s.param) for s in steps] == [
        (StepKind.CHECK, dm.Register.PMAX),
        (StepKind.CHECK, dm.Register.VMAX),
        (StepKind.CHECK, dm.Register.TMAX),
        (StepKind.WRITE, dm.Register.TIMEOUT),
        (StepKind.ENSURE, dm.Register.CTRL_MODE),
    ]
    assert [s.value for s in steps[:3]] == [m.ranges.pmax, m.ranges.vmax, m.ranges.tmax]
    assert steps[3].value == round(TABLE.motor_timeout_ms * 1e-3 / dm.TIMEOUT_UNIT_S)
    assert steps[4].value == dm.ControlMode.MIT
    assert "VMAX register reads 3 " in steps[1].mismatch("x", 3.0)


# --- RobStride -------------------------------------------------------------------------------------------

RS_TABLE = MotorTable.from_toml(
    "".join(
        f"""
[[motor]]
joint = "a{k}"
family = "robstride"
motor_id = {k}
model = "O3"
kp = 20.0
kd = 1.0
lower = -1.0
upper = 1.0
max_velocity = 2.0
limit_spd = 6.0
limit_cur = 10.0
limit_torque = 8.0
"""
        for k in (1, 7, 127)
    )
)
RS_MOTORS = RS_TABLE.motors


@given(m=st.sampled_from(RS_MOTORS), q=finite, v=finite, kp=st.floats(-10, 600), kd=st.floats(-1, 6), t=finite)
def test_robstride_mit_frames_are_byte_identical(m, q, v, kp, kd, t):
    assert ROBSTRIDE.mit(m, q, v, kp, kd, t) == rs.encode_mit(m.motor_id, m.ranges, rs.MitCommand(q, v, kp, kd, t))
    assert ROBSTRIDE.extended_ids and protocol_for("robstride") is ROBSTRIDE


@pytest.mark.parametrize("m", RS_MOTORS, ids=lambda m: m.joint)
def test_robstride_system_and_parameter_frames_are_byte_identical(m):
    assert ROBSTRIDE.enable(m) == rs.encode_enable(m.motor_id, rs.HOST_ID)
    assert ROBSTRIDE.disable(m) == rs.encode_stop(m.motor_id, clear_faults=False, host_id=rs.HOST_ID)
    assert ROBSTRIDE.clear_faults(m) == rs.encode_stop(m.motor_id, clear_faults=True, host_id=rs.HOST_ID)
    assert ROBSTRIDE.set_zero(m) == rs.encode_set_zero(m.motor_id, rs.HOST_ID)
    assert ROBSTRIDE.request_state(m) == rs.encode_stop(m.motor_id, clear_faults=False)
    for p, value in ((rs.Param.RUN_MODE, 0), (rs.Param.LIMIT_TORQUE, 8.0), (rs.Param.CAN_TIMEOUT, 20000)):
        assert ROBSTRIDE.read_param(m, p) == rs.encode_read_param(m.motor_id, p, rs.HOST_ID)
        assert ROBSTRIDE.write_param(m, p, value) == rs.encode_write_param(m.motor_id, p, value, rs.HOST_ID)
        reply = rs.encode_read_param_reply(m.motor_id, p, value)
        assert ROBSTRIDE.sender(reply.arbitration_id, True) == ROBSTRIDE.reply_key(m) == m.motor_id
        assert ROBSTRIDE.param_reply(m, reply.arbitration_id, reply.data, p, write=False) == value
        assert ROBSTRIDE.param_reply(m, reply.arbitration_id, reply.data, rs.Param.LIMIT_SPD, write=False) is None
        failed = rs.encode_read_param_reply(m.motor_id, p, None)
        assert math.isnan(ROBSTRIDE.param_reply(m, failed.arbitration_id, failed.data, p, write=False))
    # Host requests and standard frames are no replies of a motor.
    assert ROBSTRIDE.sender(ROBSTRIDE.enable(m).arbitration_id, True) is None and ROBSTRIDE.sender(0x11, False) is None
    # A fault report is routed to its motor and names every fault-word bit; warnings alone name nothing.
    word = rs.FaultWord.OVERVOLTAGE | rs.FaultWord.PHASE_A_OVERCURRENT
    report = rs.encode_fault_report(m.motor_id, word, rs.WarningWord.MOTOR_OVER_TEMPERATURE)
    assert ROBSTRIDE.sender(report.arbitration_id, True) == m.motor_id
    assert ROBSTRIDE.fault_report(m, report.arbitration_id, report.data) == {"OVERVOLTAGE", "PHASE_A_OVERCURRENT"}
    warning = rs.encode_fault_report(m.motor_id, rs.FaultWord(0), rs.WarningWord.MOTOR_OVER_TEMPERATURE)
    assert ROBSTRIDE.fault_report(m, warning.arbitration_id, warning.data) == frozenset()
    fb = rs.encode_feedback(
        m.motor_id, m.ranges, mode=rs.MotorMode.MOTOR, faults=rs.FeedbackFault(0), position=0, velocity=0, torque=0, temperature=30
    )
    assert ROBSTRIDE.fault_report(m, fb.arbitration_id, fb.data) is None
    assert DAMIAO.fault_report(MOTORS[0], 0x11, bytes(8)) is None


@given(
    m=st.sampled_from(RS_MOTORS),
    mode=st.sampled_from(list(rs.MotorMode)),
    bits=st.integers(0, 0x3F),
    q=finite,
    v=finite,
    t=finite,
    temp=st.floats(0, 150),
)
def test_robstride_feedback_decodes_as_robstride_does_with_every_fault_bit_named(m, mode, bits, q, v, t, temp):
    faults = rs.FeedbackFault(bits)
    f = rs.encode_feedback(m.motor_id, m.ranges, mode=mode, faults=faults, position=q, velocity=v, torque=t, temperature=temp)
    ref = rs.decode_feedback(f.arbitration_id, f.data, m.ranges)
    fb = ROBSTRIDE.feedback(m, f.arbitration_id, f.data)
    assert (fb.motor_id, fb.position, fb.velocity, fb.torque, fb.temperature) == (
        ref.motor_id,
        ref.position,
        ref.velocity,
        ref.torque,
        ref.temperature,
    )
    assert fb.status == rs_status_of(mode, faults) and fb.status.mode == mode.name
    assert fb.status.enabled == (mode is rs.MotorMode.MOTOR)
    assert fb.status.faults == {b.name for b in rs.FeedbackFault if b & faults}
    assert ROBSTRIDE.sender(f.arbitration_id, True) == m.motor_id


def test_robstride_setup_sets_motion_mode_timeout_and_the_tables_limits_each_read_back():
    m = RS_MOTORS[0]
    steps = ROBSTRIDE.setup(m, RS_TABLE)
    assert [(s.kind, s.param, s.value) for s in steps] == [
        (StepKind.SET, rs.Param.RUN_MODE, 0),
        (StepKind.SET, rs.Param.CAN_TIMEOUT, round(RS_TABLE.motor_timeout_ms * 1e-3 * rs.CAN_TIMEOUT_COUNTS_PER_S)),
        (StepKind.SET, rs.Param.LIMIT_SPD, 6.0),
        (StepKind.SET, rs.Param.LIMIT_CUR, 10.0),
        (StepKind.SET, rs.Param.LIMIT_TORQUE, 8.0),
    ]
