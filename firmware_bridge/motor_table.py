"""The motor table: which motor drives which joint, and the limits the bridge enforces.

A table is a TOML file (see the shipped ``firmware_bridge/motors.toml``):
``[bus]`` (bitrate, motor-side TIMEOUT), ``[bridge]`` (watchdog, enable and
shutdown settings), optional ``[models.NAME]`` mapping ranges, optional
``[channels.NAME]`` (the python-can ``interface`` and ``device`` of the channel a
motor's ``channel`` names; either left out falls back to the bus's interface and to
the channel's name as its device), and one
``[[motor]]`` per joint in the robot's joint order. A motor's ``role`` ("joint", the default, or
"held": not driven by the caller, held still at its pose at enable; see ``ROLES``). A motor's ``family`` ("damiao", the
default, or "robstride") picks the protocol the bus speaks to it, the models its
``model`` names (mapping ranges belong to the model) and the fields its entry holds beyond the
common ones: each family's ``table_rules`` (``firmware_bridge/families.py``). A Damiao motor gives
its ``master_id``; a RobStride motor replies to the host id and must give its motor-side
protections ``limit_spd`` (rad/s), ``limit_cur`` (A), ``limit_torque`` (Nm), written and
read back at start. ``[calibration] required = true`` says the table's zeros are placeholders: the bus
enables it only once a calibration (``firmware_bridge.calibration``) is applied. It is validated on load;
a wrong file raises one ``MotorTableError`` naming the file, the entry and
the field.

Units: ``lower``/``upper``/``rest``/``max_velocity`` are joint units (rad, or
metres of finger travel for a gripper); ``kp``/``kd``, ``max_tracking_error``
and ``park_tolerance`` are motor units, the same meaning on every motor. ``motor = direction * scale * joint + zero_offset``.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from firmware_bridge.damiao.frames import KD_MAX, MappingRanges
from firmware_bridge.errors import MotorTableError
from firmware_bridge.families import families, table_rules_for
from firmware_bridge.robstride.frames import RobstrideRanges

# The entry fields that only some families take, and which family takes each.
FAMILY_FIELDS: dict[str, str] = {field: family for family in families() for field in table_rules_for(family).FIELDS}
# A "joint" follows the caller's targets; a "held" motor (a base wheel, a lift during arm tasks) is set up,
# watched and shut down like any other but its setpoint is fixed: its measured pose at enable, zero velocity,
# its own kp/kd (kp = 0 holds only zero speed: the MIT velocity-damping hold of a wheel).
ROLES = ("joint", "held")


@dataclass(frozen=True)
class JointMotor:
    joint: str
    channel: str | None  # None: the channel the robot is opened on (``--robot``)
    motor_id: int  # command id
    master_id: int  # feedback id
    model: str
    ranges: MappingRanges | RobstrideRanges
    direction: int  # +1 or -1
    zero_offset: float  # motor rad at joint zero
    scale: float  # motor rad per joint unit (1 for revolute joints, rad/m for a gripper)
    kp: float  # Nm/rad, motor side
    kd: float  # Nm*s/rad, motor side
    lower: float  # host soft limit, joint units
    upper: float
    max_velocity: float  # host rate limit, joint units/s
    rest: float  # park pose, joint units
    max_tracking_error: float  # motor rad; |measured - setpoint| beyond this trips (stuck, overloaded)
    park_tolerance: float  # motor rad; parked when |measured - rest| is within this
    family: str = "damiao"  # the motor family (its protocol and table rules): firmware_bridge/families.py
    motor_limits: tuple[tuple[str, float], ...] = ()  # RobStride: (limit_spd, limit_cur, limit_torque) pairs
    role: str = "joint"  # "joint": driven by the caller's targets; "held": held still at its pose at enable (``ROLES``)
    # Motor rad: the range a calibration saw this motor move through (None: uncalibrated). The bus never commands
    # it past these, whatever lower/upper say (``firmware_bridge.calibration``).
    measured_min: float | None = None
    measured_max: float | None = None

    def to_motor(self, q: float) -> float:
        return self.direction * self.scale * q + self.zero_offset

    def to_joint(self, p: float) -> float:
        return (p - self.zero_offset) / (self.direction * self.scale)

    def velocity_to_motor(self, v: float) -> float:
        return self.direction * self.scale * v

    def velocity_to_joint(self, v: float) -> float:
        return v / (self.direction * self.scale)

    def label(self, default_channel: str | None = None) -> str:
        """How messages name this motor: ``left_joint3 (id 0x03 on can0)``."""
        return f"{self.joint} (id 0x{self.motor_id:02X} on {self.channel or default_channel or 'the robot channel'})"


@dataclass(frozen=True)
class BridgeSettings:
    """Watchdog, enable and shutdown settings (the ``[bridge]`` section)."""

    max_missed_replies: int = 1  # consecutive missed replies tolerated; one more trips
    max_feedback_age_ms: float = 100.0  # wall-clock bound on any motor's last reply
    max_tracking_error: float = 0.5  # motor rad; default for motors that do not set their own
    enable_ramp_s: float = 0.5  # gains ramp from 0 to kp/kd over this time
    park_speed: float = 0.5  # fraction of each joint's max_velocity used when parking
    park_tolerance: float = 0.05  # motor rad; default for motors that do not set their own
    park_timeout_s: float = 10.0  # parking that takes longer falls back to damping
    damping_kd: float = 1.0  # Nm*s/rad used in damping (kp = 0)
    damping_s: float = 2.0  # how long damping lasts before the motors are disabled


@dataclass(frozen=True)
class ChannelSpec:
    """How one named channel is opened (a ``[channels.NAME]`` table)."""

    name: str
    interface: str | None = None  # python-can interface; None: the one the bus is opened with
    device: str | None = None  # what python-can calls the channel (can0, a serial port); None: the name
    options: tuple[tuple[str, object], ...] = ()  # more keyword arguments of the interface (set in code, not in the TOML)


@dataclass(frozen=True)
class MotorTable:
    motors: tuple[JointMotor, ...]
    bitrate: int
    motor_timeout_ms: float  # written to RID 9 TIMEOUT at start
    bridge: BridgeSettings
    source: str
    channels: tuple[ChannelSpec, ...] = ()  # the declared [channels.NAME] tables
    calibration_required: bool = False  # [calibration] required: no enable until a calibration is applied
    calibration: str | None = None  # the calibration file applied (firmware_bridge.calibration), None: none
    control_hz: float | None = None  # [bus] control_hz: the rate this robot is commanded at (the robot's fact, never a server's)

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(m.joint for m in self.motors)

    @property
    def policy_joints(self) -> tuple[str, ...]:
        """The joints a caller drives (role "joint"), in table order; held motors are not among them."""
        return tuple(m.joint for m in self.motors if m.role == "joint")

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Every channel the table names: declared ones, then those motors name without declaring."""
        return tuple(dict.fromkeys([c.name for c in self.channels] + [m.channel for m in self.motors if m.channel]))

    def channel(self, name: str) -> ChannelSpec:
        """How channel ``name`` opens (undeclared: the bus's interface, the name as its device)."""
        return next((c for c in self.channels if c.name == name), ChannelSpec(name))

    def with_devices(self, devices: Mapping[str, str]) -> MotorTable:
        """This table with some channels' devices replaced (``--channel NAME=DEVICE``); unknown names refused."""
        known = self.channel_names
        for name, device in devices.items():
            if name not in known:
                listed = ", ".join(known) if known else "none (every motor is on the robot channel)"
                raise MotorTableError(f"{self.source}: no channel {name!r} to set the device of; the table's channels: {listed}")
            if not isinstance(device, str) or not device:
                raise MotorTableError(f"{self.source}: channel {name!r}: the device must be a non-empty string, got {device!r}")
        channels = [replace(self.channel(n), device=devices.get(n, self.channel(n).device)) for n in known]
        # An override may point two channels at one adapter: every id on both would then reach two motors.
        check_devices({c.name: c.device or c.name for c in channels}, self.source)
        return replace(self, channels=tuple(c for c in channels if c.interface is not None or c.device is not None))

    def rest_pose(self, joints: tuple[str, ...]) -> tuple[float, ...]:
        """The rest pose of ``joints`` (joint units, in that order): where the arms stand parked, and where a run
        finds them before its approach."""
        return tuple(self.motor(name).rest for name in joints)

    def motor(self, joint: str) -> JointMotor:
        for m in self.motors:
            if m.joint == joint:
                return m
        raise MotorTableError(f"{self.source}: no motor drives joint {joint!r}; joints: {', '.join(self.joints)}")

    @classmethod
    def load(cls, path: str | Path) -> MotorTable:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise MotorTableError(f"cannot read motor table {path}: {err.strerror}") from None
        return cls.from_toml(text, source=str(path))

    @classmethod
    def default(cls) -> MotorTable:
        text = resources.files("firmware_bridge").joinpath("motors.toml").read_text()
        return cls.from_toml(text, source="firmware_bridge/motors.toml")

    @classmethod
    def from_toml(cls, text: str, source: str = "<motor table>") -> MotorTable:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise MotorTableError(f"{source}: not valid TOML: {err}") from None
        return _parse(data, source)


# --- validation ------------------------------------------------------------------------------------------

CONTROL_HZ_RANGE = (1.0, 200.0)  # [bus] control_hz; above 200 Hz no bus of these motors answers a full cycle
_BUS_FIELDS = {"bitrate": 1_000_000, "motor_timeout_ms": 100.0, "control_hz": None}
_MOTOR_REQUIRED = ("joint", "motor_id", "model", "kp", "kd", "lower", "upper", "max_velocity")
_MOTOR_OPTIONAL = {
    "role": "joint",
    "family": "damiao",
    "master_id": None,  # the feedback id: each family's table_rules say whether it is needed
    **dict.fromkeys(FAMILY_FIELDS),
    "channel": None,
    "direction": 1,
    "zero_offset": 0.0,
    "scale": 1.0,
    "rest": None,
    "max_tracking_error": None,
    "park_tolerance": None,
}


class _Where:
    """Builds the one error message: file, entry, field, what is wrong."""

    def __init__(self, source: str, entry: str):
        self.source, self.entry = source, entry

    def fail(self, field: str, problem: str) -> MotorTableError:
        return MotorTableError(f"{self.source}: {self.entry}.{field}: {problem}")

    def number(self, table: dict, field: str, *, lo=-math.inf, hi=math.inf, lo_open=False, integer=False):
        value = table[field]
        kind = "an integer" if integer else "a number"
        if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
            raise self.fail(field, f"must be {kind}, got {value!r}")
        if not math.isfinite(value) or value < lo or value > hi or (lo_open and value == lo):
            bound = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise self.fail(field, f"must lie in {bound}, got {value!r}")
        return value if integer else float(value)


def _check_keys(where: _Where, table: Any, known: set[str], required: tuple[str, ...] = ()) -> dict:
    if not isinstance(table, dict):
        raise MotorTableError(f"{where.source}: {where.entry} must be a table, got {table!r}")
    for key in table:
        if key not in known:
            raise where.fail(key, f"unknown field; known fields: {', '.join(sorted(known))}")
    for key in required:
        if key not in table:
            raise where.fail(key, "missing (required)")
    return table


def _parse(data: dict, source: str) -> MotorTable:
    _check_keys(_Where(source, "file"), data, {"bus", "bridge", "models", "channels", "calibration", "motor"}, ("motor",))
    where = _Where(source, "calibration")
    required = _check_keys(where, data.get("calibration", {}), {"required"}).get("required", False)
    if not isinstance(required, bool):
        raise where.fail("required", f"must be true or false, got {required!r}")

    where = _Where(source, "bus")
    bus = {**_BUS_FIELDS, **_check_keys(where, data.get("bus", {}), set(_BUS_FIELDS))}
    bitrate = where.number(bus, "bitrate", lo=10_000, hi=8_000_000, integer=True)
    timeout_ms = where.number(bus, "motor_timeout_ms", lo=0.05, hi=200_000.0)
    # The robot's own control rate; above 200 Hz no bus of these motors answers a full cycle in time.
    control_hz = None if bus["control_hz"] is None else where.number(bus, "control_hz", lo=CONTROL_HZ_RANGE[0], hi=CONTROL_HZ_RANGE[1])

    where = _Where(source, "bridge")
    defaults = {f.name: f.default for f in fields(BridgeSettings)}
    raw = {**defaults, **_check_keys(where, data.get("bridge", {}), set(defaults))}
    bridge = BridgeSettings(
        max_missed_replies=where.number(raw, "max_missed_replies", lo=0, hi=100, integer=True),
        max_feedback_age_ms=where.number(raw, "max_feedback_age_ms", lo=0, hi=10_000, lo_open=True),
        max_tracking_error=where.number(raw, "max_tracking_error", lo=0, lo_open=True),
        enable_ramp_s=where.number(raw, "enable_ramp_s", lo=0, hi=60),
        park_speed=where.number(raw, "park_speed", lo=0, hi=1, lo_open=True),
        park_tolerance=where.number(raw, "park_tolerance", lo=0, lo_open=True),
        park_timeout_s=where.number(raw, "park_timeout_s", lo=0, hi=600, lo_open=True),
        damping_kd=where.number(raw, "damping_kd", lo=0, hi=KD_MAX, lo_open=True),
        damping_s=where.number(raw, "damping_s", lo=0, hi=60),
    )

    models: dict[str, MappingRanges] = {}  # the table's own models, for the families that take them
    for name, spec in _check_keys(_Where(source, "models"), data.get("models", {}), set(data.get("models", {}))).items():
        where = _Where(source, f"models.{name}")
        _check_keys(where, spec, {"pmax", "vmax", "tmax"}, ("pmax", "vmax", "tmax"))
        models[name] = MappingRanges(*(where.number(spec, f, lo=0, lo_open=True) for f in ("pmax", "vmax", "tmax")))

    entries = data["motor"]
    if not isinstance(entries, list) or not entries:
        raise MotorTableError(f"{source}: needs at least one [[motor]] entry")
    motors = tuple(_parse_motor(i, entry, models, bridge, source) for i, entry in enumerate(entries))
    _check_unique(motors, source)
    channels = _parse_channels(data.get("channels", {}), motors, source)
    return MotorTable(motors, bitrate, timeout_ms, bridge, source, channels, calibration_required=required, control_hz=control_hz)


def _parse_channels(raw: Any, motors: tuple[JointMotor, ...], source: str) -> tuple[ChannelSpec, ...]:
    where = _Where(source, "channels")
    _check_keys(where, raw, set(raw) if isinstance(raw, dict) else set())
    channels = []
    for name, spec in raw.items():
        w = _Where(source, f"channels.{name}")
        _check_keys(w, spec, {"interface", "device"})
        for field in ("interface", "device"):
            if field in spec and (not isinstance(spec[field], str) or not spec[field]):
                raise w.fail(field, f"must be a non-empty string, got {spec[field]!r}")
        channels.append(ChannelSpec(name, spec.get("interface"), spec.get("device")))
    if not channels:
        return ()
    # Fail safe: once channels are declared, a motor's channel that is not one of them is a typo, not a device.
    names = [c.name for c in channels]
    for i, m in enumerate(motors):
        if m.channel not in names:
            raise _Where(source, f"motor[{i}] ({m.joint})").fail(
                "channel", f"{m.channel!r} is not a declared channel; declared: {', '.join(names)}"
            )
    used = {m.channel for m in motors}
    for c in channels:
        if c.name not in used:
            raise _Where(source, f"channels.{c.name}").fail("device", "no motor uses this channel")
    check_devices({c.name: c.device or c.name for c in channels}, source)
    return tuple(channels)


def check_devices(devices: Mapping[str, str], source: str) -> None:
    """Refuse two channels (name -> device) on one device: one physical bus, on which the ids of both channels are
    reachable twice (a target for right_joint1 would move left_joint1). A path is compared through its links
    (``/dev/diyrobot/follower-left`` and the ``/dev/ttyUSB0`` it names are one adapter)."""
    seen: dict[str, tuple[str, str]] = {}  # physical device -> (channel, device as named)
    for name, device in devices.items():
        physical = os.path.realpath(device) if device.startswith("/") else device
        if physical in seen:
            other, named = seen[physical]
            same = "" if named == device else f" ({named!r}; both are {physical!r})"
            raise _Where(source, f"channels.{name}").fail(
                "device",
                f"{device!r} is already the device of channel {other!r}{same}: two channels on one bus reach every id twice; "
                f"give each channel its own adapter or CAN interface (a table's [channels.NAME] device, or --channel NAME=DEVICE)",
            )
        seen[physical] = (name, device)


def _parse_motor(i: int, entry: Any, models: dict[str, MappingRanges], bridge: BridgeSettings, source: str) -> JointMotor:
    name = entry.get("joint") if isinstance(entry, dict) else None
    where = _Where(source, f"motor[{i}]" + (f" ({name})" if isinstance(name, str) else ""))
    m = {**_MOTOR_OPTIONAL, **_check_keys(where, entry, set(_MOTOR_REQUIRED) | set(_MOTOR_OPTIONAL), _MOTOR_REQUIRED)}

    if not isinstance(m["joint"], str) or not m["joint"]:
        raise where.fail("joint", f"must be a non-empty string, got {m['joint']!r}")
    if m["channel"] is not None and (not isinstance(m["channel"], str) or not m["channel"]):
        raise where.fail("channel", f"must be a non-empty string (or left out for the robot's channel), got {m['channel']!r}")
    if m["role"] not in ROLES:
        raise where.fail("role", f"must be one of {', '.join(map(repr, ROLES))}, got {m['role']!r}")
    if m["family"] not in families():
        raise where.fail("family", f"unknown motor family {m['family']!r}; known: {', '.join(families())}")
    rules = table_rules_for(m["family"])
    for field, family in FAMILY_FIELDS.items():
        if m[field] is not None and field not in rules.FIELDS:
            owner = table_rules_for(family).NAME
            raise where.fail(field, f'only a {owner} motor takes it (set family = "{family}")')
    models = {**rules.MODELS, **(models if rules.CUSTOM_MODELS else {})}
    if m["model"] not in models:
        raise where.fail("model", f"unknown model {m['model']!r}; known: {', '.join(models)} (or add a [models.NAME] table)")
    if m["direction"] not in (1, -1) or isinstance(m["direction"], bool):
        raise where.fail("direction", f"must be 1 or -1, got {m['direction']!r}")
    ranges = models[m["model"]]
    motor_id, master_id = rules.ids(where, m)
    limits = rules.motor_limits(where, m, ranges)
    kp_max, kd_max = rules.gain_limits(ranges)
    lower = where.number(m, "lower")
    upper = where.number(m, "upper")
    if lower >= upper:
        raise where.fail("upper", f"must be greater than lower ({lower:g}), got {upper:g}")
    rest = min(max(0.0, lower), upper) if m["rest"] is None else where.number(m, "rest", lo=lower, hi=upper)
    for field in ("max_tracking_error", "park_tolerance"):
        m[field] = getattr(bridge, field) if m[field] is None else where.number(m, field, lo=0, lo_open=True)
    motor = JointMotor(
        joint=m["joint"],
        channel=m["channel"],
        motor_id=motor_id,
        master_id=master_id,
        model=m["model"],
        ranges=ranges,
        direction=m["direction"],
        zero_offset=where.number(m, "zero_offset"),
        scale=where.number(m, "scale", lo=0, lo_open=True),
        kp=where.number(m, "kp", lo=0, hi=kp_max),
        kd=where.number(m, "kd", lo=0, hi=kd_max),
        lower=lower,
        upper=upper,
        max_velocity=where.number(m, "max_velocity", lo=0, lo_open=True),
        rest=rest,
        max_tracking_error=m["max_tracking_error"],
        park_tolerance=m["park_tolerance"],
        family=m["family"],
        motor_limits=limits,
        role=m["role"],
    )
    _check_mapping(motor, where)
    return motor


def check_representable(motor: JointMotor, where: str) -> JointMotor:
    """Refuse (MotorTableError naming ``where`` and the field) a motor whose mapping the MIT frames cannot carry;
    for values that do not come from a table file (a calibration applied to one)."""
    source, _, entry = where.rpartition(": ")
    _check_mapping(motor, _Where(source, entry))
    return motor


def _check_mapping(motor: JointMotor, where: _Where) -> None:
    """The zero offset, soft limits and rate limit must be representable in the motor's MIT mapping."""
    ranges = motor.ranges
    if not abs(motor.zero_offset) <= ranges.pmax:
        raise where.fail(
            "zero_offset", f"must lie in [{-ranges.pmax:g}, {ranges.pmax:g}] (the {motor.model}'s range), got {motor.zero_offset!r}"
        )
    for field, q in (("lower", motor.lower), ("upper", motor.upper)):
        if abs(motor.to_motor(q)) >= ranges.pmax:
            raise where.fail(field, f"maps to motor position {motor.to_motor(q):g} rad, outside the {motor.model}'s +-{ranges.pmax:g} rad")
    if motor.max_velocity * motor.scale >= ranges.vmax:
        raise where.fail(
            "max_velocity", f"maps to {motor.max_velocity * motor.scale:g} rad/s, beyond the {motor.model}'s VMAX {ranges.vmax:g}"
        )
    limits = dict(motor.motor_limits)
    if "limit_spd" in limits and motor.max_velocity * motor.scale > limits["limit_spd"]:
        raise where.fail(
            "limit_spd", f"is below the host rate limit ({motor.max_velocity * motor.scale:g} rad/s): the joint could not follow"
        )


def _check_unique(motors: tuple[JointMotor, ...], source: str) -> None:
    seen_joints: dict[str, int] = {}
    used: dict[tuple[str | None, int], str] = {}  # (channel, arbitration id) -> what uses it
    for i, m in enumerate(motors):
        where = _Where(source, f"motor[{i}] ({m.joint})")
        if m.joint in seen_joints:
            raise where.fail("joint", f"{m.joint!r} already used by motor[{seen_joints[m.joint]}]")
        seen_joints[m.joint] = i
        for field, arb_ids in table_rules_for(m.family).arbitration_ids(m).items():
            for arb in arb_ids:
                key = (m.channel, m.family, arb)
                if key in used:
                    raise where.fail(field, f"id 0x{arb:03X} on {m.channel or 'the robot channel'} is already {used[key]}")
                used[key] = f"the {field.replace('_', ' ')} of {m.joint}"
