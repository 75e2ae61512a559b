"""The one boundary between the robot's joint units and the units a bundle was trained in.

The robot side (the bridge, the safety layer, the executor) speaks the URDF's units: arm joints in radians, a gripper
in metres of finger travel. A bundle records the units of its state and actions (``Manifest.units``; absent: rad):

    rad   the robot's own (every bundle exported before units were recorded)
    deg   the DIYRobot's recordings: arm joints in degrees, each gripper as its motor angle in degrees
          (diyrobot-hardware-facts section 5), that angle being the motor table's ``direction * scale * travel + zero_offset``

``UnitConversion`` converts values both ways (a client's wire, a dataset). ``with_robot_units`` makes a local policy
take and return robot units by converting its normalization statistics once at load, the one boundary of a bundle:
the network then sees bit for bit the numbers a radian twin of it would (a value conversion in float32 before
normalizing would not: a state token can flip bins).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.core.manifest import UNITS
from kinrt_edge.core.transforms import EPS, NormStats

DEFAULT_UNITS = "rad"
GRIPPERS = frozenset(JOINT_NAMES[i] for i in GRIPPER_INDICES)
# An arm joint's statistic beyond this cannot be radians (no joint here turns more than once): degrees, most likely.
MAX_RADIANS = 2 * math.pi


def check_units(units: object, where: str = "units") -> str:
    if units not in UNITS:
        raise ConfigError(
            f"{where} {units!r}: choose rad (arm joints in radians, grippers in metres) or deg (degrees, grippers as motor angle)"
        )
    return str(units)


def radian_problems(joint_names: Sequence[str], stats: dict) -> list[str]:
    """Arm joints whose statistics (``{"state"|"actions": NormStats}``) reach beyond 2 pi: they cannot be radians."""
    problems = []
    for what, s in stats.items():
        for i, name in enumerate(joint_names):
            if name in GRIPPERS:
                continue
            reach = max(abs(float(s.q01[i])), abs(float(s.q99[i])), abs(float(s.mean[i])))
            if reach > MAX_RADIANS:
                problems.append(f"{what} {name} reaches {reach:.1f}")
    return problems


@dataclass(frozen=True)
class UnitConversion:
    """Robot units <-> a bundle's, per joint: ``bundle = factor * robot + offset`` (offset only on a gripper)."""

    units: str
    factor: np.ndarray  # (robot dim,)
    offset: np.ndarray  # (robot dim,)

    @classmethod
    def for_table(cls, units: str, joint_names: Sequence[str], table) -> UnitConversion:
        """The conversion for these joints; a gripper's motor angle comes from ``table`` (a firmware_bridge MotorTable,
        calibrated when a calibration is applied: the calibration measures the gripper's scale and zero)."""
        units = check_units(units, "the bundle's units")
        factor, offset = np.ones(len(joint_names)), np.zeros(len(joint_names))
        if units == "deg":
            motors = {m.joint: m for m in table.motors}
            for i, name in enumerate(joint_names):
                if name not in GRIPPERS:
                    factor[i] = 180.0 / math.pi
                    continue
                if name not in motors:
                    raise ConfigError(
                        f"the bundle's gripper {name} is not in the motor table {table.source}: its motor angle (units deg) "
                        "needs the table's scale; use a table that drives it"
                    )
                m = motors[name]  # motor rad = direction * scale * metres + zero_offset, then degrees
                factor[i] = math.degrees(m.direction * m.scale)
                offset[i] = math.degrees(m.zero_offset)
        return cls(units, factor, offset)

    @property
    def identity(self) -> bool:
        return bool((self.factor == 1).all() and (self.offset == 0).all())

    def to_bundle(self, x: np.ndarray) -> np.ndarray:
        """(..., robot dim) robot units -> the bundle's (float32, as the policy takes them)."""
        return (np.asarray(x, np.float64) * self.factor + self.offset).astype(np.float32)

    def to_robot(self, x: np.ndarray) -> np.ndarray:
        """(..., robot dim) the bundle's units -> robot units (float64, as the safety layer checks them)."""
        return (np.asarray(x, np.float64) - self.offset) / self.factor


def stats_in_robot_units(stats: NormStats, conversion: UnitConversion, positions: np.ndarray) -> NormStats:
    """A bundle's statistics of values in its units as the same statistics of robot-unit values: normalizing the robot
    value with them gives what normalizing the bundle value gave (and unnormalizing, the robot value), in either
    normalization mode. ``positions``: (dim,) which values are positions (a gripper's offset applies to them; a delta
    takes only the factor). The division is signed: a mirrored joint's std and q01/q99 come out negative and
    reversed, as the bundle's normalization of the mirrored value demands; the spreads carry EPS (transforms.py)
    through the conversion, so ``std + EPS`` and ``q99 - q01 + EPS`` are the bundle's divided by the factor."""
    f = conversion.factor
    offset = np.where(positions, conversion.offset, 0.0)
    value = lambda x: (np.asarray(x, np.float64) - offset) / f  # noqa: E731
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    spread = lambda width: (np.asarray(width, np.float64) + EPS) / f - EPS  # noqa: E731
    q01 = value(stats.q01)
    return NormStats(
        f32(value(stats.mean)), f32(spread(stats.std)), f32(q01), f32(q01 + spread(np.asarray(stats.q99, np.float64) - stats.q01))
    )


def with_robot_units(policy, table):
    """``policy`` taking states and returning actions in robot units: a bundle trained in other units has its
    normalization statistics converted once, here, through ``table`` (a gripper's motor angle through its scale), so
    every value it normalizes and returns is the robot's; the network sees exactly the numbers it was trained on.
    A rad bundle (and a remote policy, whose wire ``RemotePolicy`` converts) is returned as it is."""
    units = getattr(policy.manifest, "state_units", DEFAULT_UNITS)
    if units == DEFAULT_UNITS:
        return policy
    conversion = UnitConversion.for_table(units, policy.manifest.joint_names, table)
    t = policy.transform
    positions = np.ones(len(conversion.factor), bool)
    policy.transform = dataclasses.replace(
        t,
        state_stats=stats_in_robot_units(t.state_stats, conversion, positions),
        action_stats=stats_in_robot_units(t.action_stats, conversion, ~np.asarray(t.delta_mask)),
    )
    return policy
