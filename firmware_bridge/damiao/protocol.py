"""Damiao DM motors behind ``MotorProtocol``: the frames of ``damiao.frames``, and Damiao's start-up registers.

Start-up reads PMAX/VMAX/TMAX back (the frames map onto them, so a motor whose
registers disagree with the table's model would scale every command wrongly),
writes TIMEOUT (the motor disables itself when the host stops sending) and
puts the motor in MIT mode.
"""

from __future__ import annotations

from collections.abc import Sequence

from firmware_bridge.damiao import frames as dm
from firmware_bridge.errors import ProtocolError
from firmware_bridge.motor_protocol import Feedback, Frame, MotorProtocol, SetupStep, Status, StepKind
from firmware_bridge.motor_table import JointMotor, MotorTable


def _frame(f: dm.Frame) -> Frame:
    return Frame(f.arbitration_id, f.data)


def status_of(state: dm.MotorState) -> Status:
    """A Damiao state nibble as a Status: each fault state is one named fault bit."""
    faults = frozenset({state.name}) if state.is_fault else frozenset()
    return Status(enabled=state is dm.MotorState.ENABLED, mode=None, faults=faults, code=int(state))


class DamiaoProtocol(MotorProtocol):
    family = "damiao"
    extended_ids = False

    def reply_key(self, motor: JointMotor) -> int:
        return motor.master_id

    def sender(self, arbitration_id: int, is_extended_id: bool) -> int | None:
        return None if is_extended_id else arbitration_id

    def mit(self, motor: JointMotor, position: float, velocity: float, kp: float, kd: float, torque: float) -> Frame:
        return _frame(dm.encode_mit(motor.motor_id, motor.ranges, dm.MitCommand(position, velocity, kp, kd, torque)))

    def feedback(self, motor: JointMotor, arbitration_id: int, data: bytes) -> Feedback:
        fb = dm.decode_feedback(data, motor.ranges)
        if fb.motor_id != motor.motor_id & 0xF:  # the frame carries only the id's low nibble
            raise ProtocolError(
                f"reply on master id 0x{motor.master_id:02X} names motor 0x{fb.motor_id:X}, expected 0x{motor.motor_id:02X}"
            )
        return Feedback(fb.motor_id, fb.position, fb.velocity, fb.torque, float(fb.t_rotor), status_of(fb.state))

    def request_state(self, motor: JointMotor) -> Frame:
        return _frame(dm.encode_register(motor.motor_id, dm.RegisterOp.REFRESH))

    def enable(self, motor: JointMotor) -> Frame:
        return _frame(dm.encode_system(motor.motor_id, dm.SystemCommand.ENABLE))

    def disable(self, motor: JointMotor) -> Frame:
        return _frame(dm.encode_system(motor.motor_id, dm.SystemCommand.DISABLE))

    def clear_faults(self, motor: JointMotor) -> Frame:
        return _frame(dm.encode_system(motor.motor_id, dm.SystemCommand.CLEAR_ERROR))

    def set_zero(self, motor: JointMotor) -> Frame:
        return _frame(dm.encode_system(motor.motor_id, dm.SystemCommand.SET_ZERO))

    def read_param(self, motor: JointMotor, param: int) -> Frame:
        return _frame(dm.encode_register(motor.motor_id, dm.RegisterOp.READ, param))

    def write_param(self, motor: JointMotor, param: int, value: int | float) -> Frame:
        return _frame(dm.encode_register(motor.motor_id, dm.RegisterOp.WRITE, param, value))

    def param_reply(self, motor: JointMotor, arbitration_id: int, data: bytes, param: int, write: bool) -> int | float | None:
        try:
            reply = dm.decode_register(data)
        except ProtocolError:
            return None  # a late feedback frame, not this reply
        op = dm.RegisterOp.WRITE if write else dm.RegisterOp.READ
        if reply.motor_id != motor.motor_id or reply.op is not op or reply.rid != param:
            return None
        return reply.value

    def setup(self, motor: JointMotor, table: MotorTable) -> Sequence[SetupStep]:
        def range_mismatch(rid: dm.Register, expected: float):
            return lambda label, got: (
                f"{label}: its {rid.name} register reads {got:g} but the table's {motor.model} maps +-{expected:g}; "
                f"set the motor's register with the vendor tool or fix `model` in {table.source}"
            )

        r = motor.ranges
        steps = [
            SetupStep(StepKind.CHECK, rid, rid.name, v, range_mismatch(rid, v), rel_tol=1e-4)
            for rid, v in ((dm.Register.PMAX, r.pmax), (dm.Register.VMAX, r.vmax), (dm.Register.TMAX, r.tmax))
        ]
        units = max(1, round(table.motor_timeout_ms * 1e-3 / dm.TIMEOUT_UNIT_S))
        steps.append(
            SetupStep(
                StepKind.WRITE,
                dm.Register.TIMEOUT,
                "TIMEOUT",
                units,
                lambda label, got: f"{label}: TIMEOUT write of {units} was answered with {got}",
            )
        )
        steps.append(
            SetupStep(
                StepKind.ENSURE,
                dm.Register.CTRL_MODE,
                "CTRL_MODE",
                int(dm.ControlMode.MIT),
                lambda label, got: f"{label}: CTRL_MODE reads {got} after writing MIT ({int(dm.ControlMode.MIT)})",
            )
        )
        return steps


PROTOCOL = DamiaoProtocol()
