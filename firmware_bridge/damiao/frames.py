"""The Damiao DM-series CAN protocol as pure functions: no I/O, no state.

Frames are ``Frame(arbitration_id, data)``; every layout below is classic CAN,
8 data bytes, standard 11-bit ids.

MIT command, on the motor id (big-endian bit packing)::

    D0      D1      D2        D3              D4      D5        D6              D7
    q[15:8] q[7:0]  dq[11:4]  dq[3:0]|kp[11:8] kp[7:0] kd[11:4]  kd[3:0]|t[11:8] t[7:0]

Feedback, on the master id::

    D0           D1      D2      D3        D4             D5      D6     D7
    id|state<<4  q[15:8] q[7:0]  dq[11:4]  dq[3:0]|t[11:8] t[7:0]  T_MOS  T_rotor

System commands, on the motor id: ``FF FF FF FF FF FF FF cmd``.
Registers, on 0x7FF: ``id_lo id_hi op RID value(4, little-endian)``; the reply
on the master id has the same layout.
POS_VEL, on 0x100 + id: float32 position, float32 velocity limit (little-endian).

A value maps to an N-bit unsigned integer as ``u = (x - lo) / (hi - lo) * (2^N - 1)``
after clamping into ``[lo, hi]``, truncated like the vendor's host library, so
a decoded value lies within one quantization step of what was encoded and
re-encodes to the same bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from firmware_bridge.errors import ProtocolError
from firmware_bridge.frame import Frame

KP_MAX = 500.0  # MIT kp range is 0..500
KD_MAX = 5.0  # MIT kd range is 0..5
REGISTER_ID = 0x7FF
POS_VEL_BASE = 0x100
VEL_BASE = 0x200
CAN_ERR_BUSOFF = 0x40  # class bit in an error frame's arbitration id (linux/can/error.h)
TIMEOUT_UNIT_S = 50e-6  # RID 9 counts in units of 50 us

_SYSTEM_PREFIX = b"\xff" * 7


@dataclass(frozen=True)
class MappingRanges:
    """The symmetric ranges a motor maps its 16/12-bit fields onto (registers PMAX, VMAX, TMAX)."""

    pmax: float  # rad
    vmax: float  # rad/s
    tmax: float  # Nm


class SystemCommand(IntEnum):
    CLEAR_ERROR = 0xFB
    ENABLE = 0xFC
    DISABLE = 0xFD
    SET_ZERO = 0xFE


class MotorState(IntEnum):
    """The state / error nibble in feedback D0[7:4]; 0x8 and above are faults."""

    DISABLED = 0x0
    ENABLED = 0x1
    OVERVOLTAGE = 0x8
    UNDERVOLTAGE = 0x9
    OVERCURRENT = 0xA
    MOS_OVERHEAT = 0xB
    ROTOR_OVERHEAT = 0xC
    COMMUNICATION_LOST = 0xD
    OVERLOAD = 0xE

    @property
    def is_fault(self) -> bool:
        return self >= 0x8


class RegisterOp(IntEnum):
    READ = 0x33
    WRITE = 0x55
    SAVE = 0xAA
    REFRESH = 0xCC


class Register(IntEnum):
    UV_VALUE = 0
    KT_VALUE = 1
    OT_VALUE = 2
    OC_VALUE = 3
    ACC = 4
    DEC = 5
    MAX_SPD = 6
    MST_ID = 7
    ESC_ID = 8
    TIMEOUT = 9
    CTRL_MODE = 10
    DAMP = 11
    INERTIA = 12
    HW_VER = 13
    SW_VER = 14
    SN = 15
    NPP = 16
    RS = 17
    LS = 18
    FLUX = 19
    GR = 20
    PMAX = 21
    VMAX = 22
    TMAX = 23
    I_BW = 24
    KP_ASR = 25
    KI_ASR = 26
    KP_APR = 27
    KI_APR = 28
    OV_VALUE = 29
    GREF = 30
    DETA = 31
    V_BW = 32
    IQ_C1 = 33
    VL_C1 = 34
    CAN_BR = 35
    SUB_VER = 36
    U_OFF = 50
    V_OFF = 51
    K1 = 52
    K2 = 53
    M_OFF = 54
    DIR = 55
    P_M = 80
    XOUT = 81


# Registers holding a uint32; every other register holds a float32.
INTEGER_REGISTERS = frozenset(
    {
        Register.MST_ID,
        Register.ESC_ID,
        Register.TIMEOUT,
        Register.CTRL_MODE,
        Register.HW_VER,
        Register.SW_VER,
        Register.SN,
        Register.NPP,
        Register.CAN_BR,
        Register.SUB_VER,
    }
)


class ControlMode(IntEnum):
    MIT = 1
    POS_VEL = 2
    VEL = 3
    TORQUE_POS = 4


@dataclass(frozen=True)
class MitCommand:
    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True)
class Feedback:
    motor_id: int  # low nibble of the motor's id (all the frame carries)
    state: MotorState
    position: float  # rad, motor side
    velocity: float  # rad/s
    torque: float  # Nm
    t_mos: int  # deg C
    t_rotor: int  # deg C


@dataclass(frozen=True)
class RegisterFrame:
    motor_id: int
    op: RegisterOp
    rid: int
    value: int | float


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    if not math.isfinite(x):
        raise ProtocolError(f"cannot encode {x!r}: only finite values fit a Damiao field")
    x = min(max(x, lo), hi)
    # Truncated like the vendor's host library; the 1e-9 LSB allowance lets a decoded value re-encode to its bytes.
    return min(int((x - lo) / (hi - lo) * ((1 << bits) - 1) + 1e-9), (1 << bits) - 1)


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def step(lo: float, hi: float, bits: int) -> float:
    """One quantization step of an N-bit field over [lo, hi]."""
    return (hi - lo) / ((1 << bits) - 1)


def _check_length(data: bytes, what: str) -> bytes:
    data = bytes(data)
    if len(data) != 8:
        raise ProtocolError(f"{what} must carry 8 data bytes, got {len(data)}")
    return data


def _check_id(motor_id: int) -> None:
    if not 0 < motor_id < REGISTER_ID:
        raise ProtocolError(f"motor id 0x{motor_id:X} is outside 0x001..0x7FE")


def encode_mit(motor_id: int, ranges: MappingRanges, cmd: MitCommand) -> Frame:
    _check_id(motor_id)
    q = float_to_uint(cmd.position, -ranges.pmax, ranges.pmax, 16)
    dq = float_to_uint(cmd.velocity, -ranges.vmax, ranges.vmax, 12)
    kp = float_to_uint(cmd.kp, 0.0, KP_MAX, 12)
    kd = float_to_uint(cmd.kd, 0.0, KD_MAX, 12)
    t = float_to_uint(cmd.torque, -ranges.tmax, ranges.tmax, 12)
    data = bytes([q >> 8, q & 0xFF, dq >> 4, (dq & 0xF) << 4 | kp >> 8, kp & 0xFF, kd >> 4, (kd & 0xF) << 4 | t >> 8, t & 0xFF])
    return Frame(motor_id, data)


def decode_mit(data: bytes, ranges: MappingRanges) -> MitCommand:
    d = _check_length(data, "an MIT command")
    q = d[0] << 8 | d[1]
    dq = d[2] << 4 | d[3] >> 4
    kp = (d[3] & 0xF) << 8 | d[4]
    kd = d[5] << 4 | d[6] >> 4
    t = (d[6] & 0xF) << 8 | d[7]
    return MitCommand(
        position=uint_to_float(q, -ranges.pmax, ranges.pmax, 16),
        velocity=uint_to_float(dq, -ranges.vmax, ranges.vmax, 12),
        kp=uint_to_float(kp, 0.0, KP_MAX, 12),
        kd=uint_to_float(kd, 0.0, KD_MAX, 12),
        torque=uint_to_float(t, -ranges.tmax, ranges.tmax, 12),
    )


def encode_system(motor_id: int, command: SystemCommand) -> Frame:
    _check_id(motor_id)
    return Frame(motor_id, _SYSTEM_PREFIX + bytes([SystemCommand(command)]))


def decode_system(data: bytes) -> SystemCommand | None:
    """The system command a frame on a motor id carries, or None when it is an MIT command."""
    d = _check_length(data, "a frame on a motor id")
    if d[:7] != _SYSTEM_PREFIX or d[7] not in SystemCommand._value2member_map_:
        return None
    return SystemCommand(d[7])


def _pack_value(rid: int, value: int | float) -> bytes:
    if rid in INTEGER_REGISTERS:
        if not 0 <= int(value) <= 0xFFFFFFFF or int(value) != value:
            raise ProtocolError(f"register {Register(rid).name} holds a uint32, got {value!r}")
        return struct.pack("<I", int(value))
    if not math.isfinite(value):
        raise ProtocolError(f"register {rid} holds a finite float32, got {value!r}")
    return struct.pack("<f", float(value))


def encode_register(motor_id: int, op: RegisterOp, rid: int = 0, value: int | float = 0) -> Frame:
    """A register read / write / save / refresh request (all on 0x7FF)."""
    _check_id(motor_id)
    op = RegisterOp(op)
    payload = _pack_value(rid, value) if op is RegisterOp.WRITE else bytes(4)
    if op in (RegisterOp.SAVE, RegisterOp.REFRESH):
        rid = 0
    return Frame(REGISTER_ID, struct.pack("<HBB", motor_id, op, rid) + payload)


def encode_register_reply(motor_id: int, op: RegisterOp, rid: int, value: int | float) -> bytes:
    """What a motor answers (on its master id) to a register read or write."""
    return struct.pack("<HBB", motor_id, RegisterOp(op), rid) + _pack_value(rid, value)


def decode_register(data: bytes) -> RegisterFrame:
    """A register request or reply; the value is typed by the register it names."""
    d = _check_length(data, "a register frame")
    motor_id, op, rid = struct.unpack_from("<HBB", d)
    if op not in RegisterOp._value2member_map_:
        raise ProtocolError(f"register frame op 0x{op:02X} is none of read 0x33, write 0x55, save 0xAA, refresh 0xCC")
    fmt = "<I" if rid in INTEGER_REGISTERS else "<f"
    (value,) = struct.unpack_from(fmt, d, 4)
    return RegisterFrame(motor_id, RegisterOp(op), rid, value)


def encode_pos_vel(motor_id: int, position: float, velocity_limit: float) -> Frame:
    _check_id(motor_id)
    if not (math.isfinite(position) and math.isfinite(velocity_limit)):
        raise ProtocolError(f"POS_VEL needs finite values, got {position!r}, {velocity_limit!r}")
    return Frame(POS_VEL_BASE + motor_id, struct.pack("<ff", position, velocity_limit))


def decode_pos_vel(data: bytes) -> tuple[float, float]:
    d = _check_length(data, "a POS_VEL command")
    return struct.unpack("<ff", d)


def encode_feedback(
    motor_id: int,
    state: MotorState,
    ranges: MappingRanges,
    position: float,
    velocity: float,
    torque: float,
    t_mos: float,
    t_rotor: float,
) -> bytes:
    q = float_to_uint(position, -ranges.pmax, ranges.pmax, 16)
    dq = float_to_uint(velocity, -ranges.vmax, ranges.vmax, 12)
    t = float_to_uint(torque, -ranges.tmax, ranges.tmax, 12)
    temps = [min(max(int(round(x)), 0), 255) for x in (t_mos, t_rotor)]
    return bytes([(motor_id & 0xF) | MotorState(state) << 4, q >> 8, q & 0xFF, dq >> 4, (dq & 0xF) << 4 | t >> 8, t & 0xFF, *temps])


def decode_feedback(data: bytes, ranges: MappingRanges) -> Feedback:
    d = _check_length(data, "a feedback frame")
    nibble = d[0] >> 4
    if nibble not in MotorState._value2member_map_:
        raise ProtocolError(f"feedback state nibble 0x{nibble:X} is not a documented Damiao state")
    q = d[1] << 8 | d[2]
    dq = d[3] << 4 | d[4] >> 4
    t = (d[4] & 0xF) << 8 | d[5]
    return Feedback(
        motor_id=d[0] & 0xF,
        state=MotorState(nibble),
        position=uint_to_float(q, -ranges.pmax, ranges.pmax, 16),
        velocity=uint_to_float(dq, -ranges.vmax, ranges.vmax, 12),
        torque=uint_to_float(t, -ranges.tmax, ranges.tmax, 12),
        t_mos=d[6],
        t_rotor=d[7],
    )
