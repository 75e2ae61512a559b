"""A calibration: what was measured on one robot, and the table values it gives (zero offsets, gripper scales, limits).

A table that declares ``[calibration] required = true`` (the shipped ``diyrobot.toml``, whose
zeros are placeholders) is never enabled until a calibration is applied to it. Calibrating,
as on the DIYRobot's own host: the operator puts the robot in its rest pose (the table's
``rest``, URDF joint units), then moves every joint through its full range by hand while the
motors stay disabled. From the motor positions read (motor rad):

* rotary joint: ``zero_offset = rest_reading - direction * scale * rest`` (``direction`` and
  ``scale`` are the table's: how the robot is built); the limits are the range seen, in joint
  units, intersected with the table's (the table, and the URDF behind it, stays the outer bound);
* gripper (a joint named ``*gripper``): the range seen is the fingers' full travel, the table's
  ``lower..upper``, which gives its ``scale`` (motor rad per metre); its closed end (``lower``)
  is the end nearer the rest reading, which gives ``zero_offset`` and ``direction``.

Refused, with one ``CalibrationError`` naming the file (or recording), the joint and the field:
a rest outside the range seen, a range under 5 degrees (motor side) or a joint never seen moving,
motor ids or joints that are not the table's. A file is also checked against itself, since a hand may
have edited it: its ``direction``, ``scale`` and ``zero_offset`` must reproduce its own measured rest
(a gripper: its measured travel) within ``TOLERANCE_RAD``, and its limits must lie inside the range seen,
mapped through them; against the table, a rotary joint's ``direction`` and ``scale`` must be the table's.
Whatever a file says, the bridge never commands a motor past ``measured_min..measured_max`` (``bus``). The file is TOML, written atomically (a temp file,
then ``os.replace``): a refused or interrupted calibration leaves any older file as it was.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from datetime import UTC, datetime
from pathlib import Path

from firmware_bridge.errors import CalibrationError, MotorTableError
from firmware_bridge.motor_table import JointMotor, MotorTable, check_representable

FORMAT = 1
MIN_RANGE_RAD = math.radians(5.0)  # the host's rule: a range narrower than this was not really swept
STILL_RAD = math.radians(0.2)  # below this a joint was never seen moving (encoder noise)
# Motor rad: how far a file's mapping may miss its own readings (a 16-bit feedback step is 0.0004 rad; an
# edited direction, scale or zero offset misses by tenths of a rad).
TOLERANCE_RAD = 0.01
REDO = "make a new calibration with kinrt-edge calibrate (an edited file is not trusted)"


def is_gripper(m: JointMotor) -> bool:
    return m.joint.endswith("gripper")


def calibrated_motors(table: MotorTable) -> tuple[JointMotor, ...]:
    """The motors a calibration covers: the joints (role "joint"); held motors (wheels, a lift) keep the table's values."""
    return tuple(m for m in table.motors if m.role == "joint")


@dataclass(frozen=True)
class JointCalibration:
    joint: str
    motor_id: int
    measured_rest: float  # motor rad, read in the rest pose
    measured_min: float  # motor rad, the range seen while moved by hand
    measured_max: float
    direction: int  # the table's for a rotary joint; measured for a gripper
    zero_offset: float  # motor rad at joint zero
    scale: float  # motor rad per joint unit (measured for a gripper)
    lower: float  # joint units: the range seen, inside the table's
    upper: float
    rest: float  # joint units: the table's rest pose, where measured_rest was read
    max_velocity: float  # joint units/s: the table's, less for a gripper whose scale grew


@dataclass(frozen=True)
class Calibration:
    table: str  # the table it was made for (its source)
    created: str  # ISO 8601, UTC
    joints: tuple[JointCalibration, ...]
    source: str = "<calibration>"

    @classmethod
    def read(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise CalibrationError(
                f"cannot read calibration {path}: {err.strerror}; make one with kinrt-edge calibrate --robot ROBOT -o {path}"
            ) from None
        return cls.from_toml(text, source=str(path))

    @classmethod
    def from_toml(cls, text: str, source: str = "<calibration>") -> Calibration:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise CalibrationError(
                f"{source}: not valid TOML ({err}): a damaged or half-written calibration; make a new one with kinrt-edge calibrate"
            ) from None
        return _parse(data, source)

    def to_toml(self) -> str:
        lines = [
            "# A kinrt-edge calibration (firmware_bridge/calibration.py): measured_* are motor rad read on the robot,",
            "# the rest is what they give the motor table (joint units: rad, or metres for a gripper).",
            f"format = {FORMAT}",
            f"table = {json.dumps(self.table)}",
            f"created = {json.dumps(self.created)}",
        ]
        for j in self.joints:
            lines += ["", "[[joint]]"]
            lines += [f"{f.name} = {json.dumps(getattr(j, f.name))}" for f in fields(JointCalibration)]
        return "\n".join(lines) + "\n"

    def write(self, path: str | Path) -> Path:
        """Write atomically: the file is the whole new calibration, or whatever was there before."""
        path = Path(path)
        text = self.to_toml()
        Calibration.from_toml(text, source=str(path))  # never write what could not be read back
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path


# --- from a recording -------------------------------------------------------------------------------------


def calibrate(
    table: MotorTable,
    rest: Mapping[str, float],
    lowest: Mapping[str, float],
    highest: Mapping[str, float],
    *,
    source: str = "the recording",
    created: str | None = None,
) -> Calibration:
    """The calibration of ``table`` from motor positions (motor rad, by joint): read at rest, lowest and highest seen."""
    joints = tuple(_joint(m, rest.get(m.joint), lowest.get(m.joint), highest.get(m.joint), source) for m in calibrated_motors(table))
    created = created or datetime.now(UTC).isoformat(timespec="seconds")
    return Calibration(table.source, created, joints, source)


def _joint(m: JointMotor, rest, lo, hi, source: str) -> JointCalibration:
    def fail(field: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{source}: {m.joint}.{field}: {problem}")

    for field, value in (("measured_rest", rest), ("measured_min", lo), ("measured_max", hi)):
        if value is None or not math.isfinite(value):
            raise fail(field, f"no position was read from {m.label()}; check its power and wiring")
    _check_measured(rest, lo, hi, fail)
    if is_gripper(m):
        closed = lo if rest - lo <= hi - rest else hi  # the gripper rests (nearly) closed
        direction = 1 if closed == lo else -1
        scale = (hi - lo) / (m.upper - m.lower)
        zero = closed - direction * scale * m.lower
        lower, upper = m.lower, m.upper
        # The motor-side speed the table chose stays the bound: a steeper scale slows the fingers.
        max_velocity = min(m.max_velocity, m.max_velocity * m.scale / scale)
    else:
        direction, scale = m.direction, m.scale
        zero = rest - direction * scale * m.rest
        ends = sorted(((lo - zero) / (direction * scale), (hi - zero) / (direction * scale)))
        lower, upper = max(m.lower, ends[0]), min(m.upper, ends[1])  # the table stays the outer bound
        max_velocity = m.max_velocity
    j = JointCalibration(m.joint, m.motor_id, rest, lo, hi, direction, zero, scale, lower, upper, m.rest, max_velocity)
    _check_mapped(m, j, source)
    _check_consistent(j, fail)
    return j


def _check_measured(rest: float, lo: float, hi: float, fail) -> None:
    if lo > hi:
        raise fail("measured_max", f"{hi:g} is below measured_min {lo:g}")
    width = hi - lo
    if width < STILL_RAD:
        raise fail("measured_max", "the joint was never seen moving: move it by hand through its whole range while recording")
    if width < MIN_RANGE_RAD:
        raise fail(
            "measured_max",
            f"the joint moved through only {math.degrees(width):.1f} degrees (motor side); sweep its whole range, at least 5 degrees",
        )
    if not lo <= rest <= hi:
        raise fail(
            "measured_rest",
            f"{rest:g} rad lies outside the range seen [{lo:g}, {hi:g}]: the robot was not in its rest pose, or the sweep missed it",
        )


def _check_consistent(j: JointCalibration, fail) -> None:
    """The file's mapping must reproduce what it measured: an edited direction, scale or zero offset would put
    every joint somewhere the calibration never saw it (once 3.40 rad on an elbow whose URDF stops at 2.7)."""
    if j.joint.endswith("gripper"):
        _check_gripper(j, fail)
    else:
        predicted = j.direction * j.scale * j.rest + j.zero_offset
        if abs(predicted - j.measured_rest) > TOLERANCE_RAD:
            expected = j.measured_rest - j.direction * j.scale * j.rest
            raise fail(
                "zero_offset",
                f"{j.zero_offset:.4f} puts the rest pose ({j.rest:g} rad) at motor {predicted:.4f} rad, not at its measured_rest "
                f"{j.measured_rest:.4f} rad: expected {expected:.4f} +- {TOLERANCE_RAD:g}; {REDO}",
            )
    _check_range(j, fail)


def _check_gripper(j: JointCalibration, fail) -> None:
    """A gripper's direction, scale and zero all come from its measured travel: recompute them as ``_joint`` does."""
    lo, hi, rest = j.measured_min, j.measured_max, j.measured_rest
    direction = 1 if rest - lo <= hi - rest else -1  # the closed end is the one nearer the rest reading
    if j.direction != direction:
        near = "measured_min" if direction == 1 else "measured_max"
        raise fail(
            "direction",
            f"{j.direction} puts the closed end (lower) at the far end of the travel, but the gripper rested at "
            f"{rest:.4f} rad, nearer {near}: expected {direction}; {REDO}",
        )
    travel = j.scale * (j.upper - j.lower)
    if abs(travel - (hi - lo)) > TOLERANCE_RAD:
        expected = (hi - lo) / (j.upper - j.lower)
        raise fail(
            "scale",
            f"{j.scale:g} maps the finger travel [{j.lower:g}, {j.upper:g}] m to {travel:.4f} rad of motor travel, but the "
            f"measured travel [{lo:.4f}, {hi:.4f}] is {hi - lo:.4f} rad: expected {expected:.4f}; {REDO}",
        )
    closed = lo if direction == 1 else hi
    predicted = direction * j.scale * j.lower + j.zero_offset
    if abs(predicted - closed) > TOLERANCE_RAD:
        expected = closed - direction * j.scale * j.lower
        raise fail(
            "zero_offset",
            f"{j.zero_offset:.4f} puts the closed end (lower {j.lower:g} m) at motor {predicted:.4f} rad, not at the measured "
            f"closed end {closed:.4f} rad (the one nearer measured_rest {rest:.4f}): expected {expected:.4f} +- {TOLERANCE_RAD:g}; {REDO}",
        )


def _seen(j: JointCalibration, direction: int, scale: float) -> tuple[float, float]:
    """The range seen (measured_min..measured_max, motor rad) in joint units, through ``direction`` and ``scale``."""
    ends = ((j.measured_min - j.zero_offset) / (direction * scale), (j.measured_max - j.zero_offset) / (direction * scale))
    return min(ends), max(ends)


def _check_range(j: JointCalibration, fail) -> None:
    """The limits must lie inside the range seen; a miss names the field most likely edited."""
    unit = "m" if j.joint.endswith("gripper") else "rad"
    tol = TOLERANCE_RAD / j.scale  # joint units
    lo, hi = _seen(j, j.direction, j.scale)
    low_ok, high_ok = j.lower >= lo - tol, j.upper <= hi + tol
    if low_ok and high_ok:
        return
    seen = f"the measured range [{j.measured_min:.4f}, {j.measured_max:.4f}] rad (motor)"
    limits = f"the limits [{j.lower:g}, {j.upper:g}] {unit}"
    flipped = _seen(j, -j.direction, j.scale)
    if j.lower >= flipped[0] - tol and j.upper <= flipped[1] + tol:
        raise fail(
            "direction",
            f"{j.direction} maps {seen} to [{lo:.4f}, {hi:.4f}] {unit}, which does not hold {limits}; direction "
            f"{-j.direction} does: expected {-j.direction}; {REDO}",
        )
    if not low_ok and not high_ok and lo < 0 < hi and j.lower < 0 < j.upper:
        # Too steep a scale shrinks the range seen about the joint's zero on both sides at once.
        largest = min(lo * j.scale / j.lower, hi * j.scale / j.upper)
        raise fail(
            "scale",
            f"{j.scale:g} maps {seen} to [{lo:.4f}, {hi:.4f}] {unit}, narrower on both sides than {limits}: "
            f"expected {largest:.3g} or less; {REDO}",
        )
    field, value, bound = ("lower", j.lower, f"lower >= {lo:.4f}") if not low_ok else ("upper", j.upper, f"upper <= {hi:.4f}")
    raise fail(
        field,
        f"{value:.4f} {unit} lies outside {seen}, which direction, scale and zero_offset map to [{lo:.4f}, {hi:.4f}] {unit}: "
        f"expected {bound}; {REDO}",
    )


def _check_mapped(m: JointMotor, j: JointCalibration, source: str) -> None:
    """What the table needs of the values: a range, the rest pose inside it, a mapping the motor can carry."""
    if not j.lower < j.upper:
        raise CalibrationError(f"{source}: {m.joint}.upper: the calibrated range [{j.lower:g}, {j.upper:g}] is empty")
    if not j.lower <= m.rest <= j.upper:
        raise CalibrationError(f"{source}: {m.joint}.rest: the rest pose {m.rest:g} lies outside the calibrated [{j.lower:g}, {j.upper:g}]")
    try:
        check_representable(_mapped(m, j), f"{source}: {m.joint}")
    except MotorTableError as err:
        raise CalibrationError(str(err)) from None


def _mapped(m: JointMotor, j: JointCalibration) -> JointMotor:
    return replace(
        m,
        direction=j.direction,
        zero_offset=j.zero_offset,
        scale=j.scale,
        lower=j.lower,
        upper=j.upper,
        max_velocity=j.max_velocity,
        measured_min=j.measured_min,  # the bridge never commands the motor past the range seen
        measured_max=j.measured_max,
    )


# --- onto a table -----------------------------------------------------------------------------------------


def check_matches(table: MotorTable, calibration: Calibration) -> None:
    """Refuse a calibration made for another robot: its joints and motor ids must be the table's, in order."""
    ours = [(m.joint, m.motor_id) for m in calibrated_motors(table)]
    theirs = [(j.joint, j.motor_id) for j in calibration.joints]
    if ours == theirs:
        _check_built(table, calibration)
        return
    for k, (a, b) in enumerate(zip(ours, theirs)):
        if a != b:
            raise CalibrationError(
                f"{calibration.source}: joint[{k}]: {b[0]} (motor id {b[1]}) but {table.source} has {a[0]} (motor id {a[1]}) there: "
                f"this calibration was made for another table ({calibration.table}); calibrate this robot with kinrt-edge calibrate"
            )
    raise CalibrationError(
        f"{calibration.source}: calibrates {len(theirs)} joints, {table.source} has {len(ours)}: made for another table "
        f"({calibration.table}); calibrate this robot with kinrt-edge calibrate"
    )


def _check_built(table: MotorTable, calibration: Calibration) -> None:
    """A rotary joint's direction and scale are how the robot is built: ``calibrate`` copies the table's, so a
    calibration whose own differ was edited (or made for a table since changed) and its zero offset is not this robot's."""
    for m, j in zip(calibrated_motors(table), calibration.joints):
        if is_gripper(m):  # measured, checked against its own travel on reading
            continue
        for field in ("direction", "scale"):
            ours, theirs = getattr(m, field), getattr(j, field)
            if not math.isclose(ours, theirs, rel_tol=1e-9):
                raise CalibrationError(
                    f"{calibration.source}: {m.joint}.{field}: {theirs:g} but {table.source} has {ours:g} (how the robot is "
                    f"built; calibrate copies it): expected {ours:g}; {REDO}"
                )


def apply_calibration(table: MotorTable, calibration: Calibration) -> MotorTable:
    """``table`` with the calibration's zero offsets, directions, scales and limits; the table's limits stay the outer bound."""
    check_matches(table, calibration)
    by_joint = {j.joint: j for j in calibration.joints}
    motors = []
    for m in table.motors:
        j = by_joint.get(m.joint)
        if j is None:  # a held motor
            motors.append(m)
            continue
        # Re-bound by the table as it is now (it may have been narrowed since the calibration was made).
        bounded = replace(
            j,
            lower=max(j.lower, m.lower),
            upper=min(j.upper, m.upper),
            max_velocity=min(j.max_velocity, m.max_velocity, m.max_velocity * m.scale / j.scale),
        )
        _check_mapped(m, bounded, calibration.source)
        motors.append(_mapped(m, bounded))
    return replace(table, motors=tuple(motors), calibration=calibration.source)


# --- the file ---------------------------------------------------------------------------------------------

_TOP = {"format", "table", "created", "joint"}
_INTS = {"motor_id", "direction"}


def _parse(data: dict, source: str) -> Calibration:
    def fail(entry: str, field: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{source}: {entry}.{field}: {problem}")

    for key in data:
        if key not in _TOP:
            raise fail("file", key, f"unknown field; known fields: {', '.join(sorted(_TOP))}")
    for key in sorted(_TOP):
        if key not in data:
            raise fail("file", key, "missing (required): a damaged or half-written calibration; make a new one with kinrt-edge calibrate")
    if data["format"] != FORMAT or isinstance(data["format"], bool):
        raise fail("file", "format", f"must be {FORMAT}, got {data['format']!r}")
    for key in ("table", "created"):
        if not isinstance(data[key], str) or not data[key]:
            raise fail("file", key, f"must be a non-empty string, got {data[key]!r}")
    entries = data["joint"]
    if not isinstance(entries, list) or not entries:
        raise fail("file", "joint", "needs at least one [[joint]] entry")
    names = [f.name for f in fields(JointCalibration)]
    joints = []
    for k, entry in enumerate(entries):
        name = entry.get("joint") if isinstance(entry, dict) else None
        where = f"joint[{k}]" + (f" ({name})" if isinstance(name, str) else "")
        if not isinstance(entry, dict):
            raise fail(where, "joint", f"must be a table, got {entry!r}")
        for key in entry:
            if key not in names:
                raise fail(where, key, f"unknown field; known fields: {', '.join(names)}")
        values = {}
        for key in names:
            if key not in entry:
                raise fail(
                    where, key, "missing (required): a damaged or half-written calibration; make a new one with kinrt-edge calibrate"
                )
            value = entry[key]
            if key == "joint":
                ok = isinstance(value, str) and bool(value)
            elif key in _INTS:
                ok = isinstance(value, int) and not isinstance(value, bool)
            else:
                ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
                value = float(value) if ok else value
            if not ok:
                raise fail(where, key, f"must be {'a non-empty string' if key == 'joint' else 'a finite number'}, got {value!r}")
            values[key] = value
        j = JointCalibration(**values)
        if j.direction not in (1, -1):
            raise fail(where, "direction", f"must be 1 or -1, got {j.direction!r}")
        if not j.scale > 0:
            raise fail(where, "scale", f"must be positive, got {j.scale!r}")
        _check_measured(j.measured_rest, j.measured_min, j.measured_max, lambda field, problem, where=where: fail(where, field, problem))
        if not j.lower <= j.rest <= j.upper or not j.lower < j.upper:
            raise fail(where, "upper", f"the limits [{j.lower:g}, {j.upper:g}] must hold the rest pose {j.rest:g}")
        if not j.max_velocity > 0:
            raise fail(where, "max_velocity", f"must be positive, got {j.max_velocity!r}")
        _check_consistent(j, lambda field, problem, name=j.joint: CalibrationError(f"{source}: {name}.{field}: {problem}"))
        joints.append(j)
    return Calibration(data["table"], data["created"], tuple(joints), source)
