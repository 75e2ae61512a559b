"""Simulated RobStride motors, for tests and the virtual robot: each plugs into the one virtual-motor server.

Each ``VirtualRobstrideMotor`` answers the frames of ``firmware_bridge.robstride.frames`` the way
the firmware does: get-id with its MCU uid; enable, stop (clearing faults on request), set
zero, parameter writes and MIT commands with a type-2 feedback frame; parameter reads with
a read reply (a failed one for an index it lacks); active reporting as a feedback frame
every EPScan_time period; a type 0x15 fault report when a fault latches; the canTimeout
watchdog dropping the motor to reset mode.

The joint is a first-order velocity model at the output shaft, ``J dv/dt = tau - b v``,
driven in motion (MIT) mode by ``tau = kp (p_set - p) + kd (v_set - v) + t_ff``. The
torque is clamped to limit_torque and to limit_cur x the torque constant; with the motor
enabled the speed is clamped to limit_spd. The manuals document limit_spd for CSP mode and
limit_cur for the velocity / position modes; whether the firmware also applies them in
motion mode is unconfirmed. The simulator applies them in every mode so host code can be
tested against them: do not count on them as motion-mode protection on a real motor before
checking it there. Other run modes are stored and read back but run no control law (no
torque). Physics is integrated lazily in fixed ``1/rate_hz`` steps when a frame or a report
is due, so no thread spins between frames.

``VirtualRobstride`` is a ``VirtualMotorServer`` (``firmware_bridge.rehearsal.server``: the
thread, the timing and the fault-injection API every family shares) for RobStride motors on
one python-can bus it is given (any interface: a serial transport works like the ``virtual``
one), or on a ``can.Bus(interface="virtual", channel=...)`` it opens and closes itself. Its
own additions: ``inject_fault`` in feedback bits and fault word, ``warn``, ``reset_mode``,
``modes`` and ``back_drive``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can

from firmware_bridge.motor_protocol import Status
from firmware_bridge.motor_table import JointMotor
from firmware_bridge.rehearsal.server import RX_QUEUE_FRAMES, VirtualMotor, VirtualMotorServer
from firmware_bridge.robstride.frames import (
    CAN_TIMEOUT_COUNTS_PER_S,
    HOST_ID,
    MAX_MOTOR_ID,
    PARAMETERS,
    RS02_RANGES,
    CommType,
    FaultWord,
    FeedbackFault,
    Frame,
    MitCommand,
    MotorMode,
    Param,
    RobstrideRanges,
    RunMode,
    WarningWord,
    active_report_period_s,
    decode_active_report,
    decode_enable,
    decode_get_id,
    decode_mit,
    decode_read_param,
    decode_set_zero,
    decode_stop,
    decode_write_param,
    encode_fault_report,
    encode_feedback,
    encode_get_id_reply,
    encode_read_param_reply,
    split_id,
)
from firmware_bridge.robstride.protocol import status_of

AMBIENT_C = 25.0
MAX_CATCH_UP_STEPS = 5000  # beyond this much silence (5 s at 1 kHz) the joint has long settled
HOLD_NOTHING = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)

# Which fault-word bits a latched feedback bit reports in the 0x15 frame. The manuals list
# the two words separately and map neither onto the other: this pairing is the simulator's.
FAULT_WORD_FOR = {
    FeedbackFault.UNDERVOLTAGE: FaultWord.UNDERVOLTAGE,
    FeedbackFault.OVERCURRENT: FaultWord.PHASE_A_OVERCURRENT,
    FeedbackFault.OVER_TEMPERATURE: FaultWord.MOTOR_OVER_TEMPERATURE,
    FeedbackFault.MAGNETIC_ENCODER: FaultWord.POSITION_INIT,
    FeedbackFault.STALL_OVERLOAD: FaultWord.STALL_OVERLOAD,
    FeedbackFault.UNCALIBRATED: FaultWord.ENCODER_UNCALIBRATED,
}


def fault_word_for(faults: FeedbackFault) -> FaultWord:
    word = FaultWord(0)
    for bit, mapped in FAULT_WORD_FOR.items():
        if faults & bit:
            word |= mapped
    return word


@dataclass(frozen=True)
class JointPhysics:
    """One actuator and the link it drives, seen from the output shaft."""

    inertia: float = 0.01  # kg m^2
    damping: float = 0.05  # Nm s/rad, viscous
    torque_constant: float = 1.22  # Nm/A (RS01 manual; unconfirmed for the O3)
    max_current: float = 23.0  # A, the top of limit_cur's documented range
    rated_torque: float = 6.0  # Nm that holds the winding 55 K above ambient at steady state
    thermal_s: float = 30.0  # thermal time constant, s
    fault_temperature_c: float = 135.0  # over-temperature fault (RS02-IP67 default)
    bus_voltage: float = 48.0  # V (RS02 rated), what VBUS reads


@dataclass(frozen=True)
class VirtualMotorSpec:
    motor_id: int
    name: str = ""  # defaults to "motor<id>"
    ranges: RobstrideRanges = RS02_RANGES
    position: float = 0.0  # rad at power-on
    physics: JointPhysics = JointPhysics()
    uid: bytes | None = None  # 64-bit MCU uid; defaults to "RS" and the id

    @property
    def label(self) -> str:
        return self.name or f"motor{self.motor_id}"


def default_parameters(spec: VirtualMotorSpec) -> dict[Param, int | float]:
    """Power-on values of the writable parameters (manual defaults where it gives one)."""
    r, ph = spec.ranges, spec.physics
    return {
        Param.RUN_MODE: RunMode.MOTION,
        Param.IQ_REF: 0.0,
        Param.SPD_REF: 0.0,
        Param.LIMIT_TORQUE: r.tmax,
        Param.CUR_KP: 0.17,
        Param.CUR_KI: 0.012,
        Param.CUR_FILT_GAIN: 0.1,
        Param.LOC_REF: 0.0,
        Param.LIMIT_SPD: r.vmax,
        Param.LIMIT_CUR: ph.max_current,
        Param.ROTATION: 0,
        Param.LOC_KP: 40.0,
        Param.SPD_KP: 6.0,
        Param.SPD_KI: 0.02,
        Param.SPD_FILT_GAIN: 0.1,
        Param.ACC_RAD: 20.0,
        Param.VEL_MAX: 10.0,
        Param.ACC_SET: 10.0,
        Param.EPSCAN_TIME: 1,
        Param.CAN_TIMEOUT: 0,
        Param.ZERO_STA: 0,
    }


class VirtualRobstrideMotor(VirtualMotor):
    """One RobStride motor's firmware: mode, fault latch, parameters, watchdog, reports, dynamics."""

    extended_ids = True

    def __init__(self, spec: VirtualMotorSpec, host_id: int, now: float, rate_hz: float):
        if not 0 <= spec.motor_id <= MAX_MOTOR_ID:
            raise ValueError(f"motor id {spec.motor_id} is outside 0..127")
        super().__init__(spec.label, spec.motor_id)
        self.spec, self.physics, self.ranges, self.dt = spec, spec.physics, spec.ranges, 1.0 / rate_hz
        self.uid = bytes(spec.uid) if spec.uid is not None else b"RS" + bytes(5) + bytes([spec.motor_id])
        self.host_id = host_id  # replies go here; every request that names a host updates it
        self.params = default_parameters(spec)
        self.p = spec.position  # rad, shaft angle before set-zero
        self.zero = 0.0  # rad; set-zero shifts the reported frame
        self.v = self.torque = 0.0
        self.temperature = AMBIENT_C
        self.mode = MotorMode.RESET
        self.faults = FeedbackFault(0)
        self.fault_word = FaultWord(0)
        self.warnings = WarningWord(0)
        self.cmd = HOLD_NOTHING
        self.clock = self.last_command = now
        self.reporting = False
        self.next_report = now
        self.outbox: list[Frame] = []  # frames the motor sends on its own (fault reports)

    @property
    def position(self) -> float:
        """Reported position, motor rad."""
        return self.p - self.zero

    @property
    def status(self) -> Status:
        return status_of(self.mode, self.faults)

    def addressed(self, arbitration_id: int, data: bytes) -> bool:
        return arbitration_id & 0xFF == self.motor_id  # a request's target byte is the motor id

    def next_due(self) -> float | None:
        return self.next_report if self.reporting else None

    def on_silence(self, silent: bool) -> None:
        self.reporting = False
        self.outbox.clear()

    def inject_fault(
        self, faults: FeedbackFault = FeedbackFault(0), word: FaultWord | None = None, warnings: WarningWord = WarningWord(0)
    ) -> None:
        """Latch faults: ``faults`` show in every feedback frame, ``word`` (mapped from ``faults`` when omitted)
        in the 0x15 report. Either one disables the motor until a stop with clear-faults."""
        word = fault_word_for(FeedbackFault(faults)) if word is None else FaultWord(word)
        if not (faults or word):
            raise ValueError("inject_fault needs at least one fault bit")
        self.latch(FeedbackFault(faults), word, WarningWord(warnings))

    @property
    def run_mode(self) -> int:
        return int(self.params[Param.RUN_MODE])

    def back_drive(self, position: float, now: float) -> bool:
        """A hand moves the disabled joint to ``position`` (reported rad); refused (False) while the motor drives it."""
        self.advance(now)
        if self.mode is MotorMode.MOTOR:
            return False
        self.p, self.v = position + self.zero, 0.0
        return True

    # --- frames ---------------------------------------------------------------------------------------

    def handle(self, arbitration_id: int, data: bytes, now: float) -> list[Frame]:
        """Apply one frame addressed to this motor; return what it answers. Raises ProtocolError on a bad frame."""
        self.advance(now)
        kind, mid = split_id(arbitration_id).comm_type, self.motor_id
        if kind == CommType.MIT_CONTROL:
            frame = decode_mit(arbitration_id, data, self.ranges, motor_id=mid)
            self.last_command = now
            if self.mode is MotorMode.MOTOR and self.run_mode == RunMode.MOTION:
                self.cmd = frame.command
            return [self.feedback()]
        decoders = {
            CommType.GET_ID: decode_get_id,
            CommType.ENABLE: decode_enable,
            CommType.STOP: decode_stop,
            CommType.SET_ZERO: decode_set_zero,
            CommType.READ_PARAM: decode_read_param,
            CommType.WRITE_PARAM: decode_write_param,
            CommType.ACTIVE_REPORT: decode_active_report,
        }
        if kind not in decoders:
            return []  # a reply of another motor, or a type this firmware does not serve
        request = decoders[kind](arbitration_id, data, motor_id=mid)
        self.host_id, self.last_command = request.host_id, now
        if kind == CommType.GET_ID:
            return [encode_get_id_reply(mid, self.uid)]
        if kind == CommType.READ_PARAM:
            return [encode_read_param_reply(mid, request.index, self.read(request.index), host_id=self.host_id)]
        if kind == CommType.ENABLE:
            if not (self.faults or self.fault_word):  # a latched fault must be cleared first
                self.mode, self.cmd = MotorMode.MOTOR, HOLD_NOTHING  # enabling never applies a stale setpoint
        elif kind == CommType.STOP:
            self.mode, self.cmd = MotorMode.RESET, HOLD_NOTHING
            if request.clear_faults:
                self.faults, self.fault_word, self.warnings = FeedbackFault(0), FaultWord(0), WarningWord(0)
        elif kind == CommType.SET_ZERO:
            self.zero = self.p
            if self.mode is MotorMode.MOTOR:  # the target moves to the new zero: the joint stays put (manual 4.2.3)
                self.cmd = dataclasses.replace(self.cmd, position=0.0)
        elif kind == CommType.WRITE_PARAM:
            self.write(request.index, request.value)
        elif kind == CommType.ACTIVE_REPORT:
            self.reporting = request.enabled
            self.next_report = now + self.report_period_s
        return [self.feedback()]

    def feedback(self) -> Frame:
        return encode_feedback(
            self.motor_id,
            self.ranges,
            mode=self.mode,
            faults=self.faults,
            position=self.position,
            velocity=self.v,
            torque=self.torque,
            temperature=self.temperature,
            host_id=self.host_id,
        )

    @property
    def report_period_s(self) -> float:
        return active_report_period_s(int(self.params[Param.EPSCAN_TIME]))

    def due(self, now: float) -> list[Frame]:
        """Frames the motor sends unasked by ``now``: fault reports, then an active report if one is due."""
        out, self.outbox = self.outbox, []
        if self.reporting and now >= self.next_report:
            self.advance(now)
            out.append(self.feedback())
            self.next_report += self.report_period_s
            if self.next_report <= now:  # fell behind (a stalled thread): resume the period, no burst
                self.next_report = now + self.report_period_s
        return out

    # --- parameters ---------------------------------------------------------------------------------------

    def read(self, index: int) -> int | float | None:
        """A parameter's value, or None (a failed read) for an index the motor lacks."""
        live = {
            Param.MECH_POS: self.position,
            Param.IQF: self.torque / self.physics.torque_constant,
            Param.MECH_VEL: self.v,
            Param.VBUS: self.physics.bus_voltage,
        }
        if index in live:
            return live[index]
        return self.params.get(index)

    def write(self, index: Param, value: int | float) -> bool:
        """Store a written value, or keep the old one when the firmware would refuse it; the host reads back to know."""
        if not PARAMETERS[index].writable:
            return False
        allowed = {
            Param.LIMIT_TORQUE: 0.0 <= value <= self.ranges.tmax,  # Nm
            Param.LIMIT_SPD: 0.0 <= value <= self.ranges.vmax,  # rad/s
            Param.LIMIT_CUR: 0.0 <= value <= self.physics.max_current,  # A
            Param.EPSCAN_TIME: value >= 1,
            # Switching the control law under a running joint is refused (manual precaution 2: stop first).
            Param.RUN_MODE: value in RunMode._value2member_map_ and self.mode is not MotorMode.MOTOR,
        }.get(index, True)
        if allowed:
            self.params[index] = value
        return allowed

    # --- faults -------------------------------------------------------------------------------------------

    def latch(self, faults: FeedbackFault, word: FaultWord, warnings: WarningWord = WarningWord(0)) -> None:
        """Faults disable the motor and stay until a stop with clear-faults; each change sends a fault report."""
        new_faults, new_word, new_warnings = self.faults | faults, self.fault_word | word, self.warnings | warnings
        if (new_faults, new_word, new_warnings) == (self.faults, self.fault_word, self.warnings):
            return
        self.faults, self.fault_word, self.warnings = new_faults, new_word, new_warnings
        if new_faults or new_word:
            self.mode, self.cmd = MotorMode.RESET, HOLD_NOTHING
        self.outbox.append(encode_fault_report(self.motor_id, self.fault_word, self.warnings, host_id=self.host_id))

    # --- physics ------------------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Integrate from the last update to ``now`` in fixed steps; the canTimeout expires on its step."""
        steps = int((now - self.clock) / self.dt)
        if steps <= 0:
            return
        timeout_s = int(self.params[Param.CAN_TIMEOUT]) / CAN_TIMEOUT_COUNTS_PER_S
        for _ in range(min(steps, MAX_CATCH_UP_STEPS)):
            self.clock += self.dt
            if self.mode is MotorMode.MOTOR and timeout_s > 0 and self.clock - self.last_command > timeout_s:
                self.mode, self.cmd = MotorMode.RESET, HOLD_NOTHING  # reset mode, no fault bit (manual 3.3.6)
            self._step(self.dt)
        self.clock = max(self.clock, now - self.dt)

    def _step(self, dt: float) -> None:
        ph = self.physics
        gain = dt / ph.inertia
        driving = self.mode is MotorMode.MOTOR and self.run_mode == RunMode.MOTION
        if driving:
            c = self.cmd
            spring = c.kp * (c.position + self.zero - self.p) + c.kd * c.velocity + c.torque
            # Damping (kd and viscous) is implicit, so a stiff kd never makes the model ring.
            v = (self.v + gain * spring) / (1.0 + gain * (c.kd + ph.damping))
            tau = spring - c.kd * v
            limit = min(float(self.params[Param.LIMIT_TORQUE]), float(self.params[Param.LIMIT_CUR]) * ph.torque_constant)
            if abs(tau) > limit:
                tau = math.copysign(limit, tau)
                v = (self.v + gain * tau) / (1.0 + gain * ph.damping)
        else:
            tau, v = 0.0, self.v / (1.0 + gain * ph.damping)
        if self.mode is MotorMode.MOTOR:
            speed = float(self.params[Param.LIMIT_SPD])
            v = min(max(v, -speed), speed)
        if self.stuck:  # the jammed shaft does not turn, whatever the motor pushes
            v = 0.0
        self.torque, self.v = tau, v
        self.p += v * dt
        heat = 55.0 * (tau / ph.rated_torque) ** 2  # K above ambient at steady state
        self.temperature += dt * (AMBIENT_C + heat - self.temperature) / ph.thermal_s
        if self.temperature > ph.fault_temperature_c:
            self.latch(FeedbackFault.OVER_TEMPERATURE, FaultWord.MOTOR_OVER_TEMPERATURE)


def virtual_motor(m: JointMotor, position: float, now: float, rate_hz: float = 1000.0) -> VirtualRobstrideMotor:
    """The family registry's factory: a table entry's motor at ``position`` (motor rad) at power-on."""
    return VirtualRobstrideMotor(VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=position), HOST_ID, now, rate_hz)


class VirtualRobstride(VirtualMotorServer):
    """RobStride motors on one python-can bus, answered from a serving thread."""

    def __init__(
        self,
        motors: Sequence[VirtualMotorSpec],
        channel: str | None = None,
        *,
        bus: can.BusABC | None = None,
        host_id: int = HOST_ID,
        rate_hz: float = 1000.0,
        seed: int = 0,
        rx_queue_frames: int = RX_QUEUE_FRAMES,
    ):
        if (channel is None) == (bus is None):
            raise ValueError("give a virtual channel name or a python-can bus, not both")
        ids = [m.motor_id for m in motors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"motor ids must be unique, got {ids}")
        now = time.monotonic()
        name = channel or str(getattr(bus, "channel_info", "bus"))
        super().__init__(
            {name: [VirtualRobstrideMotor(m, host_id, now, rate_hz) for m in motors]},
            buses={name: bus} if bus is not None else None,
            seed=seed,
            rx_queue_frames=rx_queue_frames,
            name="virtual-robstride",
        )

    # --- inspection ---------------------------------------------------------------------------------------

    def modes(self) -> dict[str, MotorMode]:
        with self._lock:
            self._present()
            return {name: m.mode for name, m in self.motors.items()}

    def back_drive(self, key: str | int, position: float) -> bool:
        """Move a disabled motor by hand to ``position`` (reported rad); False (and nothing moves) while it is enabled."""
        return self.act(key, lambda m, now: m.back_drive(position, now))

    # --- fault injection ----------------------------------------------------------------------------------

    def warn(self, key: str | int, warnings: WarningWord = WarningWord.MOTOR_OVER_TEMPERATURE) -> None:
        """Raise a warning: reported in a 0x15 frame, the motor keeps running."""
        self.act(key, lambda m, now: m.latch(FeedbackFault(0), FaultWord(0), WarningWord(warnings)))

    def reset_mode(self, key: str | int, run_mode: RunMode = RunMode.POSITION_PP) -> None:
        """The motor drops out of motion mode on its own, as after a brown-out: reset mode, run_mode changed,
        active reports off. MIT commands then do nothing until the host rewrites run_mode 0 and enables."""

        def reset(m: VirtualRobstrideMotor, now: float) -> None:
            m.mode, m.cmd, m.reporting = MotorMode.RESET, HOLD_NOTHING, False
            m.params[Param.RUN_MODE] = RunMode(run_mode)

        self.act(key, reset)
