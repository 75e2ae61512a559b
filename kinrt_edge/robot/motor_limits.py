"""A motor table checked against the URDF: the table may narrow the robot's limits, never widen them.

``firmware_bridge`` validates a table on its own terms (types, ids, what the motor's
MIT mapping can represent) but knows nothing of the robot's kinematics, and must not:
it never imports ``kinrt_edge``. The robot side meets both, so the check lives here and
:meth:`kinrt_edge.robot.can_robot.CanRobot.open` runs it before any bus or motor opens.

Held motors (``role = "held"``: the DIYRobot's Damiao base wheels and lift) are not in the
URDF nor in the policy's state; only the table's own checks bound them.

Units agree without conversion: a table's ``lower``/``upper``/``rest``/``max_velocity``
are joint units (rad, or metres of finger travel for a gripper; ``scale`` only maps them
to motor rad), the units of the URDF's command joints (``urdf/README.md``).
"""

from __future__ import annotations

from pathlib import Path

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.errors import ConfigError, RobotMismatchError
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.safety.robot_model import RobotModel, load_robot_model


def load_motor_table(motors: str | Path | MotorTable | None = None, model: RobotModel | None = None) -> MotorTable:
    """A motor table (a TOML file, one already loaded, or the shipped default), checked against the robot."""
    table = motors if isinstance(motors, MotorTable) else MotorTable.load(motors) if motors else MotorTable.default()
    # Only the policy's joints (role "joint") must be the 14, in order; held motors (base, lift) may be added anywhere.
    if table.policy_joints != JOINT_NAMES:
        raise RobotMismatchError(
            f'{table.source} drives {list(table.policy_joints)} (role "joint"); the policy\'s joint order is {list(JOINT_NAMES)}'
        )
    return check_motor_table(table, model)


def check_motor_table(table: MotorTable, model: RobotModel | None = None) -> MotorTable:
    """Return ``table`` if every joint's limits, rest pose and velocity lie inside the URDF's; else raise ConfigError."""
    model = model or load_robot_model()
    index = {name: i for i, name in enumerate(model.joint_names)}
    for m in table.motors:
        if m.role == "held":  # not part of the arm model: the bridge alone bounds it (its table entry)
            continue
        if m.joint not in index:
            raise RobotMismatchError(f"{table.source}: {m.joint}: the URDF ({model.urdf_path.name}) has no such command joint")
        i = index[m.joint]
        unit = "m" if i in GRIPPER_INDICES else "rad"
        lo, hi, vmax = float(model.lower[i]), float(model.upper[i]), float(model.velocity[i])
        # Exact comparisons (NaN fails them too): the shipped table sits at or inside these bounds.
        for field, value in (("lower", m.lower), ("upper", m.upper), ("rest", m.rest)):
            if not lo <= value <= hi:
                raise _outside(table, m.joint, field, f"{value!r} {unit}", f"the URDF's [{lo!r}, {hi!r}] {unit}", model)
        if not 0 < m.max_velocity <= vmax:
            velocity, bound = f"{m.max_velocity!r} {unit}/s", f"the URDF's velocity limit (0, {vmax!r}] {unit}/s"
            raise _outside(table, m.joint, "max_velocity", velocity, bound, model)
    return table


def _outside(table: MotorTable, joint: str, field: str, value: str, bound: str, model: RobotModel) -> ConfigError:
    return ConfigError(
        f"{table.source}: {joint}.{field} = {value} lies outside {bound} ({model.urdf_path.name}); "
        "a motor table may only narrow the URDF's limits"
    )
