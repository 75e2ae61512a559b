"""Simulated Damiao motors, for tests and the virtual robot: each plugs into the one virtual-motor server.

Each motor of a motor table becomes a ``VirtualDamiaoMotor`` that answers every frame
the way a Damiao motor does: a feedback frame on its master id after each MIT /
POS_VEL / VEL command and each system command, register replies on the master
id for 0x7FF reads and writes (PMAX/VMAX/TMAX in RID 21-23, TIMEOUT in RID 9),
the MIT law ``T = kp*(p_des-p) + kd*(v_des-v) + t_ff`` clamped to TMAX, an
inertia + viscous + Coulomb friction + gravity load integrated at a fixed rate,
rotor and MOS temperatures rising with torque, over-temperature faults, and the
TIMEOUT watchdog that disables the motor and reports 0xD.

Physics is integrated lazily: when a frame reaches a motor, its state is
stepped from its last update to now in fixed ``1/rate_hz`` steps (the TIMEOUT
expiry lands on its exact step), so no thread spins between frames.

``VirtualFirmware`` is a ``VirtualMotorServer`` (``firmware_bridge.rehearsal.server``: the
thread, the timing and the fault-injection API every family shares) for the Damiao motors
of a table, each on its channel's ``can.Bus(interface="virtual", channel=...)``; its own
addition is ``states()``, the motors' state nibbles.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from firmware_bridge.damiao.frames import (
    POS_VEL_BASE,
    REGISTER_ID,
    TIMEOUT_UNIT_S,
    VEL_BASE,
    ControlMode,
    MappingRanges,
    MitCommand,
    MotorState,
    Register,
    RegisterOp,
    SystemCommand,
    decode_mit,
    decode_pos_vel,
    decode_register,
    decode_system,
    encode_feedback,
    encode_register_reply,
)
from firmware_bridge.damiao.protocol import status_of
from firmware_bridge.frame import Frame
from firmware_bridge.motor_protocol import Status
from firmware_bridge.motor_table import JointMotor, MotorTable
from firmware_bridge.rehearsal.server import RX_QUEUE_FRAMES, VirtualMotor, VirtualMotorServer

AMBIENT_C = 25.0


@dataclass(frozen=True)
class Physics:
    """One motor and the link it drives, seen from the motor shaft."""

    inertia: float = 0.01  # kg m^2
    viscous: float = 0.05  # Nm s/rad
    coulomb: float = 0.05  # Nm
    gravity: float = 0.0  # Nm; load torque -gravity * sin(p)
    rated_torque: float = 3.0  # Nm that heats the rotor 55 K above ambient at steady state
    thermal_s: float = 60.0  # thermal time constant
    hard_stop_margin: float = 0.2  # motor rad beyond the table's soft limits


def physics_for(motor: JointMotor) -> Physics:
    """Plausible DIYRobot loads: heavy shoulder/elbow motors carry gravity, wrists and grippers little."""
    rated = motor.ranges.tmax / 3
    if motor.scale != 1.0:  # a gripper
        return Physics(inertia=0.002, viscous=0.02, coulomb=0.02, rated_torque=rated)
    if motor.joint.endswith(("joint2", "joint3")):
        return Physics(inertia=0.03, viscous=0.1, coulomb=0.1, gravity=2.0, rated_torque=rated)
    return Physics(inertia=0.005, viscous=0.03, coulomb=0.05, rated_torque=rated)


class VirtualDamiaoMotor(VirtualMotor):
    """One Damiao motor's firmware: registers, state, fault latch, watchdog, dynamics."""

    extended_ids = False

    def __init__(self, spec: JointMotor, position: float, physics: Physics, now: float, rate_hz: float):
        """``position``: where the joint is at power-on, in joint units."""
        super().__init__(spec.joint, spec.motor_id)
        self.spec, self.physics, self.dt = spec, physics, 1.0 / rate_hz
        self.registers: dict[int, int | float] = {
            Register.OT_VALUE: 80.0,
            Register.MST_ID: spec.master_id,
            Register.ESC_ID: spec.motor_id,
            Register.TIMEOUT: 0,
            Register.CTRL_MODE: ControlMode.MIT,
            Register.PMAX: spec.ranges.pmax,
            Register.VMAX: spec.ranges.vmax,
            Register.TMAX: spec.ranges.tmax,
        }
        self.p = spec.to_motor(position)  # shaft angle, motor frame before set-zero
        self.zero = 0.0  # set-zero shifts the reported frame
        self.v = self.torque = 0.0
        self.t_mos = self.t_rotor = AMBIENT_C
        self.enabled = False
        self.fault: MotorState | None = None
        self.cmd = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
        self.target: tuple[float, float] | None = None  # POS_VEL target and velocity limit, or VEL velocity
        self.reference = self.p  # POS_VEL's moving setpoint
        self.clock = self.last_command = now
        lo, hi = sorted((spec.to_motor(spec.lower), spec.to_motor(spec.upper)))
        self.stops = (lo - physics.hard_stop_margin, hi + physics.hard_stop_margin)

    @property
    def ranges(self) -> MappingRanges:
        r = self.registers
        return MappingRanges(float(r[Register.PMAX]), float(r[Register.VMAX]), float(r[Register.TMAX]))

    @property
    def state(self) -> MotorState:
        if self.fault is not None:
            return self.fault
        return MotorState.ENABLED if self.enabled else MotorState.DISABLED

    @property
    def joint_position(self) -> float:
        return self.spec.to_joint(self.p)

    @property
    def position(self) -> float:
        """Joint units (the table's mapping of the shaft angle)."""
        return self.joint_position

    @property
    def status(self) -> Status:
        return status_of(self.state)

    def inject_fault(self, fault: MotorState) -> None:
        if not MotorState(fault).is_fault:
            raise ValueError(f"{fault!r} is not a fault nibble (0x8 and above)")
        self.latch(MotorState(fault))

    def latch(self, fault: MotorState) -> None:
        """A fault disables the motor and stays until a clear-error command."""
        self.fault, self.enabled = fault, False

    # --- frames -------------------------------------------------------------------------------------------

    def addressed(self, arbitration_id: int, data: bytes) -> bool:
        mid = self.spec.motor_id
        if arbitration_id == REGISTER_ID:  # the register frame names its motor in its first two bytes
            return int.from_bytes(data[:2].ljust(2, b"\0"), "little") == mid
        return arbitration_id in (mid, POS_VEL_BASE + mid, VEL_BASE + mid)

    def handle(self, arbitration_id: int, data: bytes, now: float) -> list[Frame]:
        """Apply one frame addressed to this motor; its reply goes out on the master id."""
        payload = self._apply(arbitration_id, data, now)
        return [] if payload is None else [Frame(self.spec.master_id, payload)]

    def _apply(self, arbitration_id: int, data: bytes, now: float) -> bytes | None:
        self.advance(now)
        s = self.spec
        if arbitration_id == REGISTER_ID:
            return self._register(decode_register(data))
        self.last_command = now  # every command frame feeds the TIMEOUT watchdog
        if arbitration_id == s.motor_id:
            command = decode_system(data)
            if command is None:
                if self.enabled and self.registers[Register.CTRL_MODE] == ControlMode.MIT:
                    self.cmd = decode_mit(data, self.ranges)
            elif command is SystemCommand.ENABLE:
                if self.fault is None:
                    self.enabled, self.target = True, None
                    self.cmd = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)  # enabling never applies a stale setpoint
                    self.reference = self.p
            elif command is SystemCommand.DISABLE:
                self.enabled = False
            elif command is SystemCommand.CLEAR_ERROR:
                self.fault = None
            elif command is SystemCommand.SET_ZERO and not self.enabled:
                self.zero = self.p
        elif arbitration_id == POS_VEL_BASE + s.motor_id:
            if self.enabled and self.registers[Register.CTRL_MODE] == ControlMode.POS_VEL:
                position, limit = decode_pos_vel(data)
                self.target = (position + self.zero, abs(limit))
        elif arbitration_id == VEL_BASE + s.motor_id:
            if self.enabled and self.registers[Register.CTRL_MODE] == ControlMode.VEL:
                (velocity,) = struct.unpack_from("<f", bytes(data).ljust(4, b"\0"))
                self.target = (0.0, velocity)
        return self.feedback()

    def feedback(self) -> bytes:
        return encode_feedback(
            self.spec.motor_id, self.state, self.ranges, self.p - self.zero, self.v, self.torque, self.t_mos, self.t_rotor
        )

    def _register(self, frame) -> bytes | None:
        mid = self.spec.motor_id
        if frame.op is RegisterOp.REFRESH:
            return self.feedback()
        if frame.op is RegisterOp.SAVE:
            return struct.pack("<HBB", mid, RegisterOp.SAVE, 1) + bytes(4)
        if frame.op is RegisterOp.WRITE:
            self.registers[frame.rid] = frame.value
        return encode_register_reply(mid, frame.op, frame.rid, self.registers.get(frame.rid, 0))

    # --- physics ------------------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Integrate from the last update to ``now`` in fixed steps, expiring the TIMEOUT on its step."""
        steps = int((now - self.clock) / self.dt)
        if steps <= 0:
            return
        timeout = int(self.registers.get(Register.TIMEOUT, 0)) * TIMEOUT_UNIT_S
        for _ in range(min(steps, 5000)):  # beyond 5 s of silence the state has long settled
            self.clock += self.dt
            if self.enabled and timeout > 0 and self.clock - self.last_command > timeout:
                self.latch(MotorState.COMMUNICATION_LOST)
            self._step(self.dt)
        self.clock = max(self.clock, now - self.dt)

    def _step(self, dt: float) -> None:
        ph, tmax = self.physics, self.ranges.tmax
        tau = 0.0
        if self.enabled:
            mode = self.registers[Register.CTRL_MODE]
            if mode == ControlMode.MIT:
                c = self.cmd
                tau = c.kp * (c.position + self.zero - self.p) + c.kd * (c.velocity - self.v) + c.torque
            elif mode == ControlMode.POS_VEL and self.target is not None:
                goal, limit = self.target
                self.reference += max(-limit * dt, min(limit * dt, goal - self.reference))
                tau = 20.0 * (self.reference - self.p) - 1.0 * self.v
            elif mode == ControlMode.VEL and self.target is not None:
                tau = 1.0 * (self.target[1] - self.v)
            tau = max(-tmax, min(tmax, tau))
        self.torque = tau
        if self.stuck:
            self.v = 0.0
        else:
            accel = (tau - ph.gravity * math.sin(self.p)) / ph.inertia
            self.v = (self.v + dt * accel) / (1.0 + dt * ph.viscous / ph.inertia)  # viscous term implicit
            self.v -= math.copysign(min(abs(self.v), dt * ph.coulomb / ph.inertia), self.v)  # never past zero
            self.p += self.v * dt
            lo, hi = self.stops
            if not lo <= self.p <= hi:
                self.p, self.v = min(max(self.p, lo), hi), 0.0
        # Heating grows with torque squared; MOS heats at half the rotor's rate.
        heat = 55.0 * (tau / ph.rated_torque) ** 2
        self.t_rotor += dt * (heat - (self.t_rotor - AMBIENT_C)) / ph.thermal_s
        self.t_mos += dt * (0.5 * heat - (self.t_mos - AMBIENT_C)) / ph.thermal_s
        limit = float(self.registers.get(Register.OT_VALUE, 80.0))
        if self.fault is None and self.t_rotor > limit:
            self.latch(MotorState.ROTOR_OVERHEAT)
        elif self.fault is None and self.t_mos > limit:
            self.latch(MotorState.MOS_OVERHEAT)


def virtual_motor(m: JointMotor, position: float, now: float, rate_hz: float = 1000.0) -> VirtualDamiaoMotor:
    """The family registry's factory: a table entry's motor at ``position`` (motor rad) at power-on."""
    return VirtualDamiaoMotor(m, m.to_joint(position), physics_for(m), now, rate_hz)


class VirtualFirmware(VirtualMotorServer):
    """All Damiao motors of a table, each answering on its channel's virtual bus."""

    def __init__(
        self,
        table: MotorTable,
        channel: str,
        *,
        positions: Mapping[str, float] | Sequence[float] | None = None,
        physics: Mapping[str, Physics] | None = None,
        rate_hz: float = 1000.0,
        seed: int = 0,
        rx_queue_frames: int = RX_QUEUE_FRAMES,
    ):
        """``positions``: power-on joint positions (joint units), by joint or in table order; by default the rest pose."""
        now = time.monotonic()
        if positions is None:
            positions = {m.joint: m.rest for m in table.motors}
        elif not isinstance(positions, Mapping):
            positions = dict(zip(table.joints, positions, strict=True))
        physics = physics or {}
        self.table = table
        channels: dict[str, list[VirtualDamiaoMotor]] = {}
        for m in table.motors:
            motor = VirtualDamiaoMotor(m, float(positions[m.joint]), physics.get(m.joint) or physics_for(m), now, rate_hz)
            channels.setdefault(m.channel or channel, []).append(motor)
        super().__init__(channels, seed=seed, rx_queue_frames=rx_queue_frames, name="virtual-firmware")

    def states(self) -> dict[str, MotorState]:
        """Each motor's state nibble now."""
        with self._lock:
            self._present()
            return {joint: motor.state for joint, motor in self.motors.items()}
