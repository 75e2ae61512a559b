"""RobStride motors behind ``MotorProtocol``: the 29-bit frames of ``robstride.frames``, host id 0xFD.

Start-up sets, then reads back, each motor's run_mode = 0 (motion/MIT mode, the only
mode whose command the bus sends), its canTimeout (the motor drops to reset mode when
the host stops sending) and the motor-side protections limit_spd / limit_cur /
limit_torque from the table. A RobStride write is answered by a feedback frame, not an
echo, so every value is confirmed by reading it back.

Feedback carries the mode and six fault bits in its id: every ``FeedbackFault`` bit is
reported by name, and only mode MOTOR counts as enabled, so a motor that resets,
calibrates or times out while commanded trips the watchdog. Type 0x15 fault reports are
kept: their fault-word bits (some of which, like OVERVOLTAGE, have no feedback bit) are
named in the trip of the next feedback frame, which shows the motor faulted or reset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from firmware_bridge.errors import ProtocolError
from firmware_bridge.motor_protocol import Feedback, Frame, MotorProtocol, SetupStep, Status, StepKind
from firmware_bridge.motor_table import JointMotor, MotorTable
from firmware_bridge.robstride import frames as rs

FLOAT32_REL_TOL = 1e-6  # a float read back from the motor went through float32


def _frame(f: rs.Frame) -> Frame:
    return Frame(f.arbitration_id, f.data)


def status_of(mode: rs.MotorMode, faults: rs.FeedbackFault) -> Status:
    names = frozenset(bit.name for bit in rs.FeedbackFault if bit & faults)
    return Status(enabled=mode is rs.MotorMode.MOTOR, mode=mode.name, faults=names, code=int(faults))


class RobstrideProtocol(MotorProtocol):
    family = "robstride"
    extended_ids = True
    host_id = rs.HOST_ID

    def reply_key(self, motor: JointMotor) -> int:
        return motor.motor_id

    def sender(self, arbitration_id: int, is_extended_id: bool) -> int | None:
        if not is_extended_id:
            return None
        parts = rs.split_id(arbitration_id)
        if parts.target != self.host_id or parts.comm_type not in (rs.CommType.FEEDBACK, rs.CommType.READ_PARAM, rs.CommType.FAULT_REPORT):
            return None
        return parts.area2 & 0xFF

    def mit(self, motor: JointMotor, position: float, velocity: float, kp: float, kd: float, torque: float) -> Frame:
        return _frame(rs.encode_mit(motor.motor_id, motor.ranges, rs.MitCommand(position, velocity, kp, kd, torque)))

    def feedback(self, motor: JointMotor, arbitration_id: int, data: bytes) -> Feedback:
        if rs.split_id(arbitration_id).comm_type != rs.CommType.FEEDBACK:
            raise ProtocolError(f"expected a feedback frame (type 0x02), got id 0x{arbitration_id:08X}")
        fb = rs.decode_feedback(arbitration_id, data, motor.ranges, motor_id=motor.motor_id)
        return Feedback(fb.motor_id, fb.position, fb.velocity, fb.torque, fb.temperature, status_of(fb.mode, fb.faults))

    def fault_report(self, motor: JointMotor, arbitration_id: int, data: bytes) -> frozenset[str] | None:
        if rs.split_id(arbitration_id).comm_type != rs.CommType.FAULT_REPORT:
            return None
        report = rs.decode_fault_report(arbitration_id, data, motor_id=motor.motor_id)
        return frozenset(bit.name for bit in rs.FaultWord if bit & report.faults)  # warnings alone trip nothing

    def request_state(self, motor: JointMotor) -> Frame:
        # RobStride has no side-effect-free state request; a stop without clear-faults is answered by
        # feedback and changes nothing on a motor that is not running (and stops one that is: fail safe).
        return _frame(rs.encode_stop(motor.motor_id, clear_faults=False, host_id=self.host_id))

    def enable(self, motor: JointMotor) -> Frame:
        return _frame(rs.encode_enable(motor.motor_id, self.host_id))

    def disable(self, motor: JointMotor) -> Frame:
        return _frame(rs.encode_stop(motor.motor_id, clear_faults=False, host_id=self.host_id))

    def clear_faults(self, motor: JointMotor) -> Frame:
        return _frame(rs.encode_stop(motor.motor_id, clear_faults=True, host_id=self.host_id))

    def set_zero(self, motor: JointMotor) -> Frame:
        return _frame(rs.encode_set_zero(motor.motor_id, self.host_id))

    def read_param(self, motor: JointMotor, param: int) -> Frame:
        return _frame(rs.encode_read_param(motor.motor_id, param, self.host_id))

    def write_param(self, motor: JointMotor, param: int, value: int | float) -> Frame:
        return _frame(rs.encode_write_param(motor.motor_id, param, value, self.host_id))

    def param_reply(self, motor: JointMotor, arbitration_id: int, data: bytes, param: int, write: bool) -> int | float | None:
        if write:  # a write is answered by a feedback frame: the bus reads the value back
            return None
        try:
            if rs.split_id(arbitration_id).comm_type != rs.CommType.READ_PARAM:
                return None
            reply = rs.decode_read_param_reply(arbitration_id, data, motor_id=motor.motor_id)
        except ProtocolError:
            return None
        if reply.index != param:
            return None
        return reply.value if reply.ok else math.nan  # a failed read never matches a wanted value

    def setup(self, motor: JointMotor, table: MotorTable) -> Sequence[SetupStep]:
        def refused(name: str, value, unit: str):
            return lambda label, got: (
                f"{label}: {name} reads {got!r} after writing {value!r}{unit}; the motor refused it "
                f"(is it running, or the value outside its range?), fix {table.source} or stop the motor first"
            )

        limits = dict(motor.motor_limits)
        timeout = max(1, round(table.motor_timeout_ms * 1e-3 * rs.CAN_TIMEOUT_COUNTS_PER_S))
        wanted = [
            (rs.Param.RUN_MODE, "run_mode", int(rs.RunMode.MOTION), " (motion mode)", 0.0),
            (rs.Param.CAN_TIMEOUT, "can_timeout", timeout, " counts", 0.0),
            (rs.Param.LIMIT_SPD, "limit_spd", limits["limit_spd"], " rad/s", FLOAT32_REL_TOL),
            (rs.Param.LIMIT_CUR, "limit_cur", limits["limit_cur"], " A", FLOAT32_REL_TOL),
            (rs.Param.LIMIT_TORQUE, "limit_torque", limits["limit_torque"], " Nm", FLOAT32_REL_TOL),
        ]
        return [SetupStep(StepKind.SET, p, name, v, refused(name, v, unit), rel_tol=tol) for p, name, v, unit, tol in wanted]


PROTOCOL = RobstrideProtocol()
