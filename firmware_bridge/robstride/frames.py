"""The RobStride private CAN protocol as pure functions: no I/O, no state.

The DIYRobot's arm joints are RobStride O3 actuators. Every frame is a CAN 2.0B
extended frame with 8 data bytes at 1 Mbit/s; the 29-bit id carries the frame's
meaning::

    bits 28-24   comm type      (CommType)
    bits 23-8    "area 2"       the host id in a request (0x00FD on the DIYRobot);
                                the torque in an MIT command; motor id, fault
                                bits and mode in a feedback frame
    bits 7-0     target         the motor id in a request, the host id in a reply

Host -> motor (area 2 = host id unless noted)::

    0x00 get id          data 8 x 00                  -> reply 0x00: area2 = motor id, target 0xFE, data = 64-bit MCU uid
    0x01 MIT command     area2 = torque u16           data = pos, vel, kp, kd as big-endian u16 (no host id in the frame)
    0x03 enable          data 8 x 00                  -> feedback
    0x04 stop            data[0] = 1 clears faults    -> feedback
    0x06 set zero        data[0] = 1                  -> feedback
    0x11 read parameter  idx_lo idx_hi 00 00 00*4     -> reply 0x11: area2 = status << 8 | motor id, same index, value at data[4:8]
    0x12 write parameter idx_lo idx_hi 00 00 value    -> feedback (value: float32 / u8 / u16 / u32, little-endian)
    0x18 active report   01 02 03 04 05 06 on/off 08  -> feedback; then a feedback frame every EPScan_time period

Motor -> host (target = host id)::

    0x02 feedback        area2 = mode << 14 | fault bits << 8 | motor id
                         data = pos, vel, torque as big-endian u16, temperature u16 x 0.1 degC
    0x15 fault report    area2 = motor id; data = fault word u32, warning word u32 (little-endian, see FaultWord)

A value maps onto the full 16-bit range linearly, ``u = (x - lo) / (hi - lo) * 65535``
after clamping into ``[lo, hi]``, rounded to the nearest integer (RobStride's sample
code truncates; rounding halves the worst-case error, and either decodes the same
on the motor). So a decoded value lies within half a step of what was encoded and
re-encodes to the same bytes. The ranges belong to the motor model (``RobstrideRanges``)
and are always passed in.

Sources: KinRT's host code (/work/shared/reference/diyrobot-hardware-facts.md, sections 2
and 8) for the id layout, the frame types and run_mode 0x7005; RobStride's official ROS
sample (RobStride/robstride_ros_sample: parameter index list, fault bits at id bits 16-21,
mode at bits 22-23, the 0xFE get-id reply); the RobStride RS01 and RS02-IP67 user manuals
(chapter 4, "communication protocol", as transcribed in public repositories) for the
fault-frame words, the read-reply status byte, the active-report period and the parameter
table. What could not be confirmed is marked "unconfirmed" where it is used.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum, IntEnum, IntFlag
from types import MappingProxyType
from typing import NamedTuple

from firmware_bridge.errors import ProtocolError
from firmware_bridge.frame import Frame

HOST_ID = 0xFD  # the DIYRobot host's id (KinRT), also the id in RobStride's manual examples
GET_ID_REPLY_TARGET = 0xFE  # a get-id reply's target byte, in place of a host id
MAX_MOTOR_ID = 0x7F  # CAN_ID is a uint8 limited to 0..127 (parameter table, CAN_ID 0x200A)
MAX_EXTENDED_ID = 0x1FFFFFFF
U16_MAX = 0xFFFF
TEMPERATURE_UNIT_C = 0.1  # feedback temperature counts, degC per count
CAN_TIMEOUT_COUNTS_PER_S = 20000  # canTimeout (0x7028): 20000 counts = 1 s, 0 disables (manual)
ACTIVE_REPORT_BASE_S = 0.010  # EPScan_time = 1 reports every 10 ms ...
ACTIVE_REPORT_STEP_S = 0.005  # ... and each count above 1 adds 5 ms (manual)

_ACTIVE_REPORT_MAGIC = bytes([1, 2, 3, 4, 5, 6])  # data[0:6] of a type 0x18 request


class ExtendedId(NamedTuple):
    comm_type: int  # bits 28-24
    area2: int  # bits 23-8
    target: int  # bits 7-0


class CommType(IntEnum):
    """Bits 28-24 of the id: what the frame is."""

    GET_ID = 0x00
    MIT_CONTROL = 0x01  # "operation control mode" command
    FEEDBACK = 0x02
    ENABLE = 0x03
    STOP = 0x04  # also the version read (data 00 C4 ...), which this module does not speak
    SET_ZERO = 0x06
    SET_CAN_ID = 0x07  # named only: changing ids is a bench operation, not the bridge's
    READ_PARAM = 0x11
    WRITE_PARAM = 0x12  # RAM only; lost at power-off unless saved
    FAULT_REPORT = 0x15
    SAVE_PARAMS = 0x16  # named only (RS01/RS02 manuals; the facts file's addendum calls 0x16 baud rate: unconfirmed)
    SET_BAUD = 0x17  # named only (manuals)
    ACTIVE_REPORT = 0x18
    SET_PROTOCOL = 0x19  # named only: private / CANopen / MIT protocol, takes effect after power-cycling


class MotorMode(IntEnum):
    """Bits 22-23 of a feedback id ((area2 >> 14) & 3): the motor's state machine."""

    RESET = 0  # idle: no torque (after power-on, stop, a fault, or a CAN timeout)
    CALIBRATION = 1  # encoder calibration running
    MOTOR = 2  # enabled and running ("Motor mode [Run]")


class RunMode(IntEnum):
    """Parameter run_mode (0x7005, uint8): which control law an enabled motor runs."""

    MOTION = 0  # motion / MIT ("operation control") mode: the type 0x01 command; the power-on default
    POSITION_PP = 1  # profile position: loc_ref with vel_max / acc_set
    VELOCITY = 2  # spd_ref with limit_cur / acc_rad
    CURRENT = 3  # iq_ref
    ZERO_CALIBRATION = 4  # only RobStride's ROS sample names 4 ("Set_Zero_mode"); the RS02 table lists none: unconfirmed
    POSITION_CSP = 5  # cyclic synchronous position: loc_ref with limit_spd


class FeedbackFault(IntFlag):
    """The six fault bits of a feedback id ((area2 >> 8) & 0x3F, id bits 16-21).

    Their place and width are confirmed by the facts file (KinRT) and RobStride's ROS
    sample; their names come from the RS01 / RS02-IP67 manuals (the facts file names none).
    """

    UNDERVOLTAGE = 1 << 0  # id bit 16: bus voltage below the protection level (12 V on the RS02-IP67)
    OVERCURRENT = 1 << 1  # id bit 17: three-phase overcurrent (CyberGear and some drivers: "driver fault")
    OVER_TEMPERATURE = 1 << 2  # id bit 18: motor over-temperature
    MAGNETIC_ENCODER = 1 << 3  # id bit 19: magnetic encoder ("magnetic coding") fault
    STALL_OVERLOAD = 1 << 4  # id bit 20: stall / locked-rotor overload ("gridlock"); the CyberGear manual: HALL encoder fault
    UNCALIBRATED = 1 << 5  # id bit 21: the encoder was never calibrated


class FaultWord(IntFlag):
    """data[0:4] of a type 0x15 fault report (RS01 / RS02-IP67 manuals, "fault feedback frame").

    The manuals do not give the byte order; little-endian, like every other multi-byte
    field in a RobStride data area, is assumed (unconfirmed).
    """

    MOTOR_OVER_TEMPERATURE = 1 << 0  # motor thermistor over its limit (135 degC on the RS02-IP67)
    DRIVER_CHIP = 1 << 1  # the gate-driver chip reported a fault
    UNDERVOLTAGE = 1 << 2  # bus voltage below the protection level
    OVERVOLTAGE = 1 << 3  # bus voltage above the protection level (60 V on the RS02-IP67)
    PHASE_B_OVERCURRENT = 1 << 4  # phase B current sampling overcurrent
    PHASE_C_OVERCURRENT = 1 << 5  # phase C current sampling overcurrent
    ENCODER_UNCALIBRATED = 1 << 7  # the motor encoder is not calibrated
    HARDWARE_ID = 1 << 8  # hardware identification fault
    POSITION_INIT = 1 << 9  # position initialization fault
    STALL_OVERLOAD = 1 << 14  # the stall / overload protection algorithm tripped
    PHASE_A_OVERCURRENT = 1 << 16  # phase A current sampling overcurrent


class WarningWord(IntFlag):
    """data[4:8] of a type 0x15 fault report."""

    MOTOR_OVER_TEMPERATURE = 1 << 0  # motor temperature above the warning level


class ParamType(Enum):
    """How a parameter's value sits in data[4:8] (little-endian, zero padded)."""

    U8 = "<B"
    U16 = "<H"
    I16 = "<h"
    U32 = "<I"
    F32 = "<f"


class Param(IntEnum):
    """Indices of the read/write single-parameter table (types 0x11 / 0x12), units in PARAMETERS."""

    RUN_MODE = 0x7005
    IQ_REF = 0x7006
    SPD_REF = 0x700A
    LIMIT_TORQUE = 0x700B
    CUR_KP = 0x7010
    CUR_KI = 0x7011
    CUR_FILT_GAIN = 0x7014
    LOC_REF = 0x7016
    LIMIT_SPD = 0x7017
    LIMIT_CUR = 0x7018
    MECH_POS = 0x7019
    IQF = 0x701A
    MECH_VEL = 0x701B
    VBUS = 0x701C
    ROTATION = 0x701D
    LOC_KP = 0x701E
    SPD_KP = 0x701F
    SPD_KI = 0x7020
    SPD_FILT_GAIN = 0x7021
    ACC_RAD = 0x7022
    VEL_MAX = 0x7024
    ACC_SET = 0x7025
    EPSCAN_TIME = 0x7026
    CAN_TIMEOUT = 0x7028
    ZERO_STA = 0x7029


class ParamSpec(NamedTuple):
    type: ParamType
    writable: bool
    meaning: str  # with its unit


# The table in RobStride's manuals (RS01 / RS02-IP67 section 4.1.14) and ROS sample. The
# documented ranges differ by model (e.g. limit_torque 0-17 Nm on the RS01, 0-14 Nm on
# the RS02-IP67), so they are not here: a motor model's limits belong to the model.
PARAMETERS: MappingProxyType[Param, ParamSpec] = MappingProxyType(
    {
        Param.RUN_MODE: ParamSpec(ParamType.U8, True, "control mode (RunMode)"),
        Param.IQ_REF: ParamSpec(ParamType.F32, True, "current-mode Iq command, A"),
        Param.SPD_REF: ParamSpec(ParamType.F32, True, "velocity-mode speed command, rad/s"),
        Param.LIMIT_TORQUE: ParamSpec(ParamType.F32, True, "torque limit, Nm"),
        Param.CUR_KP: ParamSpec(ParamType.F32, True, "current loop kp"),
        Param.CUR_KI: ParamSpec(ParamType.F32, True, "current loop ki"),
        Param.CUR_FILT_GAIN: ParamSpec(ParamType.F32, True, "current filter gain, 0..1"),
        Param.LOC_REF: ParamSpec(ParamType.F32, True, "position-mode target, rad"),
        Param.LIMIT_SPD: ParamSpec(ParamType.F32, True, "speed limit (documented for CSP mode), rad/s"),
        Param.LIMIT_CUR: ParamSpec(ParamType.F32, True, "current limit (documented for velocity / position modes), A"),
        Param.MECH_POS: ParamSpec(ParamType.F32, False, "load-side multi-turn angle, rad"),
        Param.IQF: ParamSpec(ParamType.F32, False, "filtered Iq, A"),
        Param.MECH_VEL: ParamSpec(ParamType.F32, False, "load-side speed, rad/s"),
        Param.VBUS: ParamSpec(ParamType.F32, False, "bus voltage, V"),
        Param.ROTATION: ParamSpec(ParamType.I16, True, "turn count (RS01 table and ROS sample; absent from the RS02-IP67 table)"),
        Param.LOC_KP: ParamSpec(ParamType.F32, True, "position loop kp"),
        Param.SPD_KP: ParamSpec(ParamType.F32, True, "speed loop kp"),
        Param.SPD_KI: ParamSpec(ParamType.F32, True, "speed loop ki"),
        Param.SPD_FILT_GAIN: ParamSpec(ParamType.F32, True, "speed filter gain"),
        Param.ACC_RAD: ParamSpec(ParamType.F32, True, "velocity-mode acceleration, rad/s^2"),
        Param.VEL_MAX: ParamSpec(ParamType.F32, True, "PP-mode speed, rad/s"),
        Param.ACC_SET: ParamSpec(ParamType.F32, True, "PP-mode acceleration, rad/s^2"),
        Param.EPSCAN_TIME: ParamSpec(ParamType.U16, True, "active report period: 1 = 10 ms, +5 ms per count"),
        Param.CAN_TIMEOUT: ParamSpec(ParamType.U32, True, "CAN timeout to reset mode, 20000 counts = 1 s, 0 = off"),
        Param.ZERO_STA: ParamSpec(ParamType.U8, True, "power-on angle range: 0 = 0..2pi, 1 = -pi..pi"),
    }
)


@dataclass(frozen=True)
class RobstrideRanges:
    """The ranges one motor model maps its 16-bit fields onto (symmetric for p, v, t; from 0 for kp, kd)."""

    pmax: float  # rad
    vmax: float  # rad/s
    tmax: float  # Nm
    kpmax: float  # Nm/rad
    kdmax: float  # Nm s/rad


# KinRT's host uses these for the O3 (facts file, section 2); they equal RobStride's published
# RS-02 ranges. Firmware 0.0.2.6 and later map position onto +-12.57 rad (4 pi) instead of
# +-12.5 (RS01 manual): a host and motor that disagree read positions 0.56 % apart, so check
# the firmware before trusting absolute positions far from zero.
RS02_RANGES = RobstrideRanges(pmax=12.5, vmax=44.0, tmax=17.0, kpmax=500.0, kdmax=5.0)
MODEL_RANGES: MappingProxyType[str, RobstrideRanges] = MappingProxyType({"O3": RS02_RANGES, "RS02": RS02_RANGES})


@dataclass(frozen=True)
class MitCommand:
    position: float  # rad
    velocity: float  # rad/s
    kp: float  # Nm/rad
    kd: float  # Nm s/rad
    torque: float  # Nm, feed-forward


@dataclass(frozen=True)
class MitFrame:
    motor_id: int
    command: MitCommand


@dataclass(frozen=True)
class Request:
    """A host request that carries nothing but its addresses (get id, enable, set zero)."""

    comm_type: CommType
    motor_id: int
    host_id: int


@dataclass(frozen=True)
class StopRequest:
    motor_id: int
    host_id: int
    clear_faults: bool


@dataclass(frozen=True)
class ActiveReportRequest:
    motor_id: int
    host_id: int
    enabled: bool


@dataclass(frozen=True)
class ParamRead:
    """A read request (type 0x11)."""

    motor_id: int
    host_id: int
    index: int  # any u16: reading an index the motor lacks gets a failed reply, not silence


@dataclass(frozen=True)
class ParamWrite:
    """A write request (type 0x12); the value is typed by its parameter."""

    motor_id: int
    host_id: int
    index: Param
    value: int | float


@dataclass(frozen=True)
class ParamReply:
    """A motor's answer to a read: ``ok`` False (status byte 1) when it could not read the index."""

    motor_id: int
    host_id: int
    index: int
    ok: bool
    value: int | float | None  # None when not ok


@dataclass(frozen=True)
class DeviceId:
    motor_id: int
    uid: bytes  # the 64-bit MCU unique identifier, as sent


@dataclass(frozen=True)
class Feedback:
    motor_id: int
    host_id: int
    mode: MotorMode
    faults: FeedbackFault
    position: float  # rad
    velocity: float  # rad/s
    torque: float  # Nm
    temperature: float  # degC


@dataclass(frozen=True)
class FaultReport:
    motor_id: int
    host_id: int
    faults: FaultWord
    warnings: WarningWord


# --- ids and fields -------------------------------------------------------------------------------------


def make_id(comm_type: int, area2: int, target: int) -> int:
    if not (0 <= comm_type <= 0x1F and 0 <= area2 <= U16_MAX and 0 <= target <= 0xFF):
        raise ProtocolError(f"id fields out of range: type 0x{comm_type:X}, area2 0x{area2:X}, target 0x{target:X}")
    return comm_type << 24 | area2 << 8 | target


def split_id(arbitration_id: int) -> ExtendedId:
    if not 0 <= arbitration_id <= MAX_EXTENDED_ID:
        raise ProtocolError(f"0x{arbitration_id:X} is not a 29-bit extended id")
    return ExtendedId(arbitration_id >> 24, arbitration_id >> 8 & U16_MAX, arbitration_id & 0xFF)


def comm_type_of(arbitration_id: int) -> CommType:
    kind = split_id(arbitration_id).comm_type
    if kind not in CommType._value2member_map_:
        raise ProtocolError(f"comm type 0x{kind:02X} is not a RobStride frame type")
    return CommType(kind)


def float_to_u16(x: float, lo: float, hi: float) -> int:
    if not math.isfinite(x):
        raise ProtocolError(f"cannot encode {x!r}: only finite values fit a RobStride field")
    x = min(max(x, lo), hi)
    return min(math.floor((x - lo) / (hi - lo) * U16_MAX + 0.5), U16_MAX)  # nearest, ties up


def u16_to_float(u: int, lo: float, hi: float) -> float:
    return u * (hi - lo) / U16_MAX + lo


def step(lo: float, hi: float) -> float:
    """One quantization step of a 16-bit field over [lo, hi]."""
    return (hi - lo) / U16_MAX


def temperature_to_u16(celsius: float) -> int:
    if not math.isfinite(celsius):
        raise ProtocolError(f"cannot encode temperature {celsius!r}")
    return min(max(math.floor(celsius / TEMPERATURE_UNIT_C + 0.5), 0), U16_MAX)


def active_report_period_s(epscan_time: int) -> float:
    """The active-report period for an EPScan_time value (1 = 10 ms, each count above adds 5 ms)."""
    return ACTIVE_REPORT_BASE_S + ACTIVE_REPORT_STEP_S * (max(int(epscan_time), 1) - 1)


def _check_motor_id(motor_id: int) -> None:
    if not 0 <= motor_id <= MAX_MOTOR_ID:
        raise ProtocolError(f"motor id 0x{motor_id:X} is outside 0x00..0x7F")


def _check_host_id(host_id: int) -> None:
    if not 0 <= host_id <= 0xFF:
        raise ProtocolError(f"host id 0x{host_id:X} is not a byte")


def _frame(comm_type: CommType, area2: int, target: int, data: bytes) -> Frame:
    return Frame(make_id(comm_type, area2, target), bytes(data))


def _open(arbitration_id: int, data: bytes, expected: CommType, what: str) -> tuple[ExtendedId, bytes]:
    """Split a frame's id, check it is ``expected`` with 8 data bytes."""
    parts = split_id(arbitration_id)
    if parts.comm_type != expected:
        raise ProtocolError(f"{what} is comm type 0x{expected:02X}, this frame is type 0x{parts.comm_type:02X}")
    data = bytes(data)
    if len(data) != 8:
        raise ProtocolError(f"{what} must carry 8 data bytes, got {len(data)}")
    return parts, data


def _check_expected(motor_id: int, expected: int | None, what: str) -> None:
    _check_motor_id(motor_id)
    if expected is not None and motor_id != expected:
        raise ProtocolError(f"{what} is from motor 0x{motor_id:02X}, expected 0x{expected:02X}")


def _request(comm_type: CommType, motor_id: int, host_id: int, data: bytes = bytes(8)) -> Frame:
    _check_motor_id(motor_id)
    _check_host_id(host_id)
    return _frame(comm_type, host_id, motor_id, data)


def _open_request(arbitration_id: int, data: bytes, expected: CommType, what: str, motor_id: int | None) -> tuple[int, int, bytes]:
    """(motor id, host id, data) of a host request; area2's high byte is not used by these requests."""
    parts, data = _open(arbitration_id, data, expected, what)
    _check_expected(parts.target, motor_id, what)
    return parts.target, parts.area2 & 0xFF, data


# --- host -> motor ------------------------------------------------------------------------------------


def encode_get_id(motor_id: int, host_id: int = HOST_ID) -> Frame:
    return _request(CommType.GET_ID, motor_id, host_id)


def decode_get_id(arbitration_id: int, data: bytes, motor_id: int | None = None) -> Request:
    if split_id(arbitration_id).target == GET_ID_REPLY_TARGET:
        raise ProtocolError("target 0xFE marks a get-id reply, not a request")
    mid, host, _ = _open_request(arbitration_id, data, CommType.GET_ID, "a get-id request", motor_id)
    return Request(CommType.GET_ID, mid, host)


def encode_mit(motor_id: int, ranges: RobstrideRanges, cmd: MitCommand) -> Frame:
    """An MIT command: torque in the id, the rest big-endian in the data. It carries no host id."""
    _check_motor_id(motor_id)
    r = ranges
    torque = float_to_u16(cmd.torque, -r.tmax, r.tmax)
    data = struct.pack(
        ">4H",
        float_to_u16(cmd.position, -r.pmax, r.pmax),
        float_to_u16(cmd.velocity, -r.vmax, r.vmax),
        float_to_u16(cmd.kp, 0.0, r.kpmax),
        float_to_u16(cmd.kd, 0.0, r.kdmax),
    )
    return _frame(CommType.MIT_CONTROL, torque, motor_id, data)


def decode_mit(arbitration_id: int, data: bytes, ranges: RobstrideRanges, motor_id: int | None = None) -> MitFrame:
    parts, data = _open(arbitration_id, data, CommType.MIT_CONTROL, "an MIT command")
    _check_expected(parts.target, motor_id, "an MIT command")
    r = ranges
    q, v, kp, kd = struct.unpack(">4H", data)
    command = MitCommand(
        position=u16_to_float(q, -r.pmax, r.pmax),
        velocity=u16_to_float(v, -r.vmax, r.vmax),
        kp=u16_to_float(kp, 0.0, r.kpmax),
        kd=u16_to_float(kd, 0.0, r.kdmax),
        torque=u16_to_float(parts.area2, -r.tmax, r.tmax),
    )
    return MitFrame(parts.target, command)


def encode_enable(motor_id: int, host_id: int = HOST_ID) -> Frame:
    return _request(CommType.ENABLE, motor_id, host_id)


def decode_enable(arbitration_id: int, data: bytes, motor_id: int | None = None) -> Request:
    mid, host, _ = _open_request(arbitration_id, data, CommType.ENABLE, "an enable request", motor_id)
    return Request(CommType.ENABLE, mid, host)


def encode_stop(motor_id: int, clear_faults: bool = False, host_id: int = HOST_ID) -> Frame:
    return _request(CommType.STOP, motor_id, host_id, bytes([1 if clear_faults else 0]) + bytes(7))


def decode_stop(arbitration_id: int, data: bytes, motor_id: int | None = None) -> StopRequest:
    mid, host, d = _open_request(arbitration_id, data, CommType.STOP, "a stop request", motor_id)
    # Type 4 also carries the version read (data 00 C4 ...): anything but 00/01 then zeros is not a stop.
    if d[0] not in (0, 1) or any(d[1:]):
        raise ProtocolError(f"type 0x04 data {d.hex(' ')} is not a stop (data[0] = 0 or 1, then zeros)")
    return StopRequest(mid, host, clear_faults=d[0] == 1)


def encode_set_zero(motor_id: int, host_id: int = HOST_ID) -> Frame:
    return _request(CommType.SET_ZERO, motor_id, host_id, bytes([1]) + bytes(7))


def decode_set_zero(arbitration_id: int, data: bytes, motor_id: int | None = None) -> Request:
    mid, host, d = _open_request(arbitration_id, data, CommType.SET_ZERO, "a set-zero request", motor_id)
    if d[0] != 1:
        raise ProtocolError(f"a set-zero request needs data[0] = 1, got {d[0]}")
    return Request(CommType.SET_ZERO, mid, host)


def encode_read_param(motor_id: int, index: int, host_id: int = HOST_ID) -> Frame:
    if not 0 <= index <= U16_MAX:
        raise ProtocolError(f"parameter index 0x{index:X} is not a u16")
    return _request(CommType.READ_PARAM, motor_id, host_id, struct.pack("<H", index) + bytes(6))


def decode_read_param(arbitration_id: int, data: bytes, motor_id: int | None = None) -> ParamRead:
    mid, host, d = _open_request(arbitration_id, data, CommType.READ_PARAM, "a parameter read", motor_id)
    return ParamRead(mid, host, struct.unpack_from("<H", d)[0])


def _spec(index: int) -> ParamSpec:
    if index not in Param._value2member_map_:
        raise ProtocolError(f"parameter 0x{index:04X} is not in the RobStride parameter table")
    return PARAMETERS[Param(index)]


def pack_param_value(index: int, value: int | float) -> bytes:
    """A parameter value as data[4:8]: its type little-endian, zero padded."""
    spec = _spec(index)
    if spec.type is ParamType.F32:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProtocolError(f"parameter 0x{index:04X} holds a finite float32, got {value!r}")
        try:
            packed = struct.pack("<f", float(value))
        except (OverflowError, struct.error):  # beyond float32's range
            raise ProtocolError(f"{value!r} overflows parameter 0x{index:04X}'s float32") from None
        if not math.isfinite(value):
            raise ProtocolError(f"parameter 0x{index:04X} holds a finite float32, got {value!r}")
        return packed
    if isinstance(value, bool) or not isinstance(value, int | float) or not float(value).is_integer():
        raise ProtocolError(f"parameter 0x{index:04X} holds an integer ({spec.type.name}), got {value!r}")
    try:
        return struct.pack(spec.type.value, int(value)).ljust(4, b"\0")
    except struct.error:
        raise ProtocolError(f"{value!r} does not fit parameter 0x{index:04X} ({spec.type.name})") from None


def unpack_param_value(index: int, raw: bytes) -> int | float:
    """data[4:8] as the parameter's value; a non-finite float32 is refused (no parameter holds one)."""
    spec = _spec(index)
    (value,) = struct.unpack_from(spec.type.value, raw)
    if spec.type is ParamType.F32 and not math.isfinite(value):
        raise ProtocolError(f"parameter 0x{index:04X} carries a non-finite float32 ({raw.hex(' ')})")
    return value


def encode_write_param(motor_id: int, index: int, value: int | float, host_id: int = HOST_ID) -> Frame:
    payload = pack_param_value(index, value)
    return _request(CommType.WRITE_PARAM, motor_id, host_id, struct.pack("<H", index) + bytes(2) + payload)


def decode_write_param(arbitration_id: int, data: bytes, motor_id: int | None = None) -> ParamWrite:
    mid, host, d = _open_request(arbitration_id, data, CommType.WRITE_PARAM, "a parameter write", motor_id)
    (index,) = struct.unpack_from("<H", d)
    value = unpack_param_value(index, d[4:8])  # refuses an index outside the table
    return ParamWrite(mid, host, Param(index), value)


def encode_active_report(motor_id: int, enabled: bool, host_id: int = HOST_ID) -> Frame:
    # data[7] = 8 as KinRT sends it; the manual shows only seven bytes.
    return _request(CommType.ACTIVE_REPORT, motor_id, host_id, _ACTIVE_REPORT_MAGIC + bytes([1 if enabled else 0, 8]))


def decode_active_report(arbitration_id: int, data: bytes, motor_id: int | None = None) -> ActiveReportRequest:
    mid, host, d = _open_request(arbitration_id, data, CommType.ACTIVE_REPORT, "an active-report switch", motor_id)
    if d[:6] != _ACTIVE_REPORT_MAGIC or d[6] not in (0, 1):
        raise ProtocolError(f"an active-report switch is 01 02 03 04 05 06 00|01 xx, got {d.hex(' ')}")
    return ActiveReportRequest(mid, host, enabled=d[6] == 1)


# --- motor -> host ------------------------------------------------------------------------------------


def encode_get_id_reply(motor_id: int, uid: bytes) -> Frame:
    _check_motor_id(motor_id)
    uid = bytes(uid)
    if len(uid) != 8:
        raise ProtocolError(f"the MCU uid is 8 bytes, got {len(uid)}")
    return _frame(CommType.GET_ID, motor_id, GET_ID_REPLY_TARGET, uid)


def decode_get_id_reply(arbitration_id: int, data: bytes, motor_id: int | None = None) -> DeviceId:
    parts, data = _open(arbitration_id, data, CommType.GET_ID, "a get-id reply")
    if parts.target != GET_ID_REPLY_TARGET:
        raise ProtocolError(f"a get-id reply has target 0xFE, got 0x{parts.target:02X}")
    if parts.area2 >> 8:
        raise ProtocolError(f"a get-id reply carries only the motor id in area 2, got 0x{parts.area2:04X}")
    _check_expected(parts.area2, motor_id, "a get-id reply")
    return DeviceId(parts.area2, data)


def encode_feedback(
    motor_id: int,
    ranges: RobstrideRanges,
    *,
    mode: MotorMode,
    faults: FeedbackFault,
    position: float,
    velocity: float,
    torque: float,
    temperature: float,
    host_id: int = HOST_ID,
) -> Frame:
    _check_motor_id(motor_id)
    _check_host_id(host_id)
    faults = FeedbackFault(faults)
    area2 = MotorMode(mode) << 14 | int(faults) << 8 | motor_id
    r = ranges
    data = struct.pack(
        ">4H",
        float_to_u16(position, -r.pmax, r.pmax),
        float_to_u16(velocity, -r.vmax, r.vmax),
        float_to_u16(torque, -r.tmax, r.tmax),
        temperature_to_u16(temperature),
    )
    return _frame(CommType.FEEDBACK, area2, host_id, data)


def decode_feedback(arbitration_id: int, data: bytes, ranges: RobstrideRanges, motor_id: int | None = None) -> Feedback:
    parts, data = _open(arbitration_id, data, CommType.FEEDBACK, "a feedback frame")
    mid, fault_bits, mode = parts.area2 & 0xFF, parts.area2 >> 8 & 0x3F, parts.area2 >> 14 & 0x3
    _check_expected(mid, motor_id, "a feedback frame")
    if mode not in MotorMode._value2member_map_:
        raise ProtocolError(f"feedback mode {mode} is none of reset 0, calibration 1, motor 2")
    r = ranges
    q, v, t, temp = struct.unpack(">4H", data)
    return Feedback(
        motor_id=mid,
        host_id=parts.target,
        mode=MotorMode(mode),
        faults=FeedbackFault(fault_bits),
        position=u16_to_float(q, -r.pmax, r.pmax),
        velocity=u16_to_float(v, -r.vmax, r.vmax),
        torque=u16_to_float(t, -r.tmax, r.tmax),
        temperature=temp * TEMPERATURE_UNIT_C,
    )


def encode_read_param_reply(motor_id: int, index: int, value: int | float | None, host_id: int = HOST_ID) -> Frame:
    """A motor's reply to a read: the value, or a failed read (status 1) when ``value`` is None."""
    _check_motor_id(motor_id)
    _check_host_id(host_id)
    if not 0 <= index <= U16_MAX:
        raise ProtocolError(f"parameter index 0x{index:X} is not a u16")
    ok = value is not None
    payload = pack_param_value(index, value) if ok else bytes(4)
    area2 = (0 if ok else 1) << 8 | motor_id
    return _frame(CommType.READ_PARAM, area2, host_id, struct.pack("<H", index) + bytes(2) + payload)


def decode_read_param_reply(arbitration_id: int, data: bytes, motor_id: int | None = None) -> ParamReply:
    parts, d = _open(arbitration_id, data, CommType.READ_PARAM, "a parameter read reply")
    mid, status = parts.area2 & 0xFF, parts.area2 >> 8
    _check_expected(mid, motor_id, "a parameter read reply")
    if status not in (0, 1):
        raise ProtocolError(f"a read reply's status byte is 0 (read) or 1 (failed), got 0x{status:02X}")
    (index,) = struct.unpack_from("<H", d)
    if status == 1:
        return ParamReply(mid, parts.target, index, ok=False, value=None)
    return ParamReply(mid, parts.target, index, ok=True, value=unpack_param_value(index, d[4:8]))


def encode_fault_report(motor_id: int, faults: FaultWord, warnings: WarningWord = WarningWord(0), host_id: int = HOST_ID) -> Frame:
    _check_motor_id(motor_id)
    _check_host_id(host_id)
    data = struct.pack("<II", int(FaultWord(faults)), int(WarningWord(warnings)))
    return _frame(CommType.FAULT_REPORT, motor_id, host_id, data)


def decode_fault_report(arbitration_id: int, data: bytes, motor_id: int | None = None) -> FaultReport:
    parts, d = _open(arbitration_id, data, CommType.FAULT_REPORT, "a fault report")
    mid = parts.area2 & 0xFF
    _check_expected(mid, motor_id, "a fault report")
    faults, warnings = struct.unpack("<II", d)
    # Undocumented bits are kept: FaultWord / WarningWord are flags, so an unknown bit survives as a value.
    return FaultReport(mid, parts.target, FaultWord(faults), WarningWord(warnings))
