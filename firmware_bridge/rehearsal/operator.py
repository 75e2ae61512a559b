"""The operator's hand on a virtual robot, so that it can be calibrated like the real one.

A real motor's zero is wherever it was mounted; a table that needs calibration (``[calibration]
required``) only guesses it. The virtual robot of such a table is therefore built with motors
whose true zero is off the table's guess by ``true_zero_error(motor_id)`` (fixed per id, a few
tenths of a rad), so calibration has something to find: ``true_motor_position`` is where a joint
physically is, whatever table or calibration reads it.

``VirtualOperator`` moves the disabled RobStride motors by hand: at ``at(t)`` every joint follows
rest -> lower -> upper -> rest of the table's range (its true motor positions), dwelling at each end.
"""

from __future__ import annotations

from firmware_bridge.errors import BridgeError
from firmware_bridge.motor_table import JointMotor, MotorTable
from firmware_bridge.rehearsal.robot import VirtualRobot

# (fraction of the sweep, where the joint is): rest, to lower, dwell, to upper, dwell, back to rest.
_SWEEP = ((0.0, "rest"), (0.15, "lower"), (0.35, "lower"), (0.65, "upper"), (0.85, "upper"), (1.0, "rest"))


def true_zero_error(motor_id: int) -> float:
    """Motor rad between a virtual motor's true zero and its table's placeholder: 0.15 to 0.45, the sign by id."""
    return round((0.15 + 0.05 * (motor_id % 7)) * (1 if motor_id % 2 else -1), 3)


def true_motor_position(m: JointMotor, q: float, table: MotorTable) -> float:
    """Where joint position ``q`` physically puts the motor (motor rad) on the virtual robot of ``table`` (uncalibrated)."""
    # Only what a calibration covers is off (the joints); held motors (wheels, a lift) are where their table says.
    return m.to_motor(q) + (true_zero_error(m.motor_id) if table.calibration_required and m.role == "joint" else 0.0)


def power_on_positions(table: MotorTable) -> dict[str, float]:
    """Every motor at its true rest pose (motor rad, by joint): ``VirtualRobot(..., motor_positions=...)``."""
    return {m.joint: true_motor_position(m, m.rest, table) for m in table.motors}


class VirtualOperator:
    """Sweeps every joint (role "joint") of a started ``VirtualRobot`` through its table range while it is disabled."""

    def __init__(self, robot: VirtualRobot, table: MotorTable):
        self.robot, self.table = robot, table
        self.motors = [m for m in table.motors if m.role == "joint"]
        other = [m.joint for m in self.motors if m.family != "robstride"]
        if other:
            raise BridgeError(f"the virtual operator moves only RobStride motors by hand; {', '.join(other)} are not")

    def at(self, fraction: float) -> None:
        """Put every joint where the sweep has it at ``fraction`` (0..1) of its time; a motor that is enabled is refused."""
        f = min(max(fraction, 0.0), 1.0)
        for m in self.motors:
            q = _along(m, f)
            if not self.robot.back_drive(m.joint, true_motor_position(m, q, self.table)):
                raise BridgeError(f"{m.joint} is enabled: a hand cannot move it")


def _along(m: JointMotor, f: float) -> float:
    points = [(t, getattr(m, name)) for t, name in _SWEEP]
    for (t0, q0), (t1, q1) in zip(points, points[1:]):
        if f <= t1:
            return q0 + (q1 - q0) * ((f - t0) / (t1 - t0) if t1 > t0 else 1.0)
    return points[-1][1]
