"""Virtual RobStride motors answering on a python-can bus, with fault injection.

Each ``VirtualRobstrideMotor`` answers the frames of ``firmware_bridge.robstride`` the way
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

``VirtualRobstride`` serves its motors from one thread, on the python-can bus it is given
(any interface: a serial transport works like the ``virtual`` one), or on a
``can.Bus(interface="virtual", channel=...)`` it opens and closes itself. Faults are
injected with its methods: ``inject_fault`` (feedback bits and fault word), ``warn``,
``silence``, ``reset_mode``, ``drop_replies``, ``delay_replies``.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import random
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import can

from firmware_bridge.errors import ProtocolError
from firmware_bridge.robstride import (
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


class VirtualRobstrideMotor:
    """One RobStride motor's firmware: mode, fault latch, parameters, watchdog, reports, dynamics."""

    def __init__(self, spec: VirtualMotorSpec, host_id: int, now: float, rate_hz: float):
        if not 0 <= spec.motor_id <= MAX_MOTOR_ID:
            raise ValueError(f"motor id {spec.motor_id} is outside 0..127")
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
        # Fault injection
        self.silent = False
        self.drop = self.delay = self.delay_s = 0.0

    @property
    def motor_id(self) -> int:
        return self.spec.motor_id

    @property
    def position(self) -> float:
        """Reported position, rad."""
        return self.p - self.zero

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
        self.torque, self.v = tau, v
        self.p += v * dt
        heat = 55.0 * (tau / ph.rated_torque) ** 2  # K above ambient at steady state
        self.temperature += dt * (AMBIENT_C + heat - self.temperature) / ph.thermal_s
        if self.temperature > ph.fault_temperature_c:
            self.latch(FeedbackFault.OVER_TEMPERATURE, FaultWord.MOTOR_OVER_TEMPERATURE)


class VirtualRobstride:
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
    ):
        if (channel is None) == (bus is None):
            raise ValueError("give a virtual channel name or a python-can bus, not both")
        ids = [m.motor_id for m in motors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"motor ids must be unique, got {ids}")
        now = time.monotonic()
        self.motors: dict[str, VirtualRobstrideMotor] = {m.label: VirtualRobstrideMotor(m, host_id, now, rate_hz) for m in motors}
        self._by_id = {m.motor_id: m for m in self.motors.values()}
        self._channel, self._given_bus = channel, bus
        self._bus: can.BusABC | None = None
        self._lock = threading.RLock()
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_received = 0
        self.errors: list[str] = []  # simulator bugs met while serving (a frame that broke it, not a bad frame)

    # --- lifecycle ----------------------------------------------------------------------------------------

    def start(self) -> VirtualRobstride:
        if self._thread is not None:
            return self
        self._stop.clear()
        self._bus = self._given_bus or can.Bus(interface="virtual", channel=self._channel)
        name = self._channel or getattr(self._bus, "channel_info", "bus")
        self._thread = threading.Thread(target=self._serve, args=(self._bus,), name=f"virtual-robstride-{name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving; shut the bus down only when this object opened it (a given bus stays its owner's)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._bus is not None and self._given_bus is None:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> VirtualRobstride:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- inspection ---------------------------------------------------------------------------------------

    def motor(self, key: str | int) -> VirtualRobstrideMotor:
        """A motor by name or by CAN id."""
        return self._by_id[key] if isinstance(key, int) else self.motors[key]

    def positions(self) -> dict[str, float]:
        """Reported positions now (rad), every motor stepped to the present."""
        now = time.monotonic()
        with self._lock:
            for m in self.motors.values():
                m.advance(now)
            return {name: m.position for name, m in self.motors.items()}

    def modes(self) -> dict[str, MotorMode]:
        now = time.monotonic()
        with self._lock:
            for m in self.motors.values():
                m.advance(now)
            return {name: m.mode for name, m in self.motors.items()}

    def back_drive(self, key: str | int, position: float) -> bool:
        """Move a disabled motor by hand to ``position`` (reported rad); False (and nothing moves) while it is enabled."""
        with self._lock:
            return self.motor(key).back_drive(position, time.monotonic())

    # --- fault injection ----------------------------------------------------------------------------------

    def _targets(self, keys: Iterable[str | int] | str | int | None) -> list[VirtualRobstrideMotor]:
        if keys is None:
            return list(self.motors.values())
        if isinstance(keys, str | int):
            keys = [keys]
        return [self.motor(k) for k in keys]

    def inject_fault(
        self,
        key: str | int,
        faults: FeedbackFault = FeedbackFault(0),
        word: FaultWord | None = None,
        warnings: WarningWord = WarningWord(0),
    ) -> None:
        """Latch faults: ``faults`` show in every feedback frame, ``word`` (mapped from ``faults`` when omitted)
        in the 0x15 report. Either one disables the motor until a stop with clear-faults."""
        word = fault_word_for(FeedbackFault(faults)) if word is None else FaultWord(word)
        if not (faults or word):
            raise ValueError("inject_fault needs at least one fault bit")
        with self._lock:
            m = self.motor(key)
            m.advance(time.monotonic())
            m.latch(FeedbackFault(faults), word, WarningWord(warnings))

    def warn(self, key: str | int, warnings: WarningWord = WarningWord.MOTOR_OVER_TEMPERATURE) -> None:
        """Raise a warning: reported in a 0x15 frame, the motor keeps running."""
        with self._lock:
            m = self.motor(key)
            m.advance(time.monotonic())
            m.latch(FeedbackFault(0), FaultWord(0), WarningWord(warnings))

    def silence(self, key: str | int, silent: bool = True) -> None:
        """The motor ignores everything and sends nothing (unpowered, miswired, wrong id)."""
        with self._lock:
            m = self.motor(key)
            m.silent, m.reporting = silent, False
            m.outbox.clear()

    def reset_mode(self, key: str | int, run_mode: RunMode = RunMode.POSITION_PP) -> None:
        """The motor drops out of motion mode on its own, as after a brown-out: reset mode, run_mode changed,
        active reports off. MIT commands then do nothing until the host rewrites run_mode 0 and enables."""
        with self._lock:
            m = self.motor(key)
            m.advance(time.monotonic())
            m.mode, m.cmd, m.reporting = MotorMode.RESET, HOLD_NOTHING, False
            m.params[Param.RUN_MODE] = RunMode(run_mode)

    def drop_replies(self, fraction: float, keys: Iterable[str | int] | str | int | None = None) -> None:
        """Lose this fraction of every frame the motors send (replies and reports)."""
        with self._lock:
            for m in self._targets(keys):
                m.drop = fraction

    def delay_replies(self, fraction: float, delay_s: float, keys: Iterable[str | int] | str | int | None = None) -> None:
        """Hold this fraction of the motors' frames back by ``delay_s`` seconds."""
        with self._lock:
            for m in self._targets(keys):
                m.delay, m.delay_s = fraction, delay_s

    # --- serving ------------------------------------------------------------------------------------------

    def _next_wake(self, delayed: list) -> float:
        """Seconds the serving thread may block in recv: until the next delayed frame or report, at most 10 ms."""
        now = time.monotonic()
        due = [delayed[0][0]] if delayed else []
        with self._lock:
            due += [m.next_report for m in self.motors.values() if m.reporting and not m.silent]
        return min([0.01, *(t - now for t in due)])

    def _serve(self, bus: can.BusABC) -> None:
        delayed: list[tuple[float, int, Frame]] = []
        order = itertools.count()
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=max(0.0, self._next_wake(delayed)))
            except can.CanError:
                msg = None  # a transport hiccup (or a cable unplugged); keep serving,
                self._stop.wait(0.005)  # but never spin on a dead link
            now = time.monotonic()
            outgoing: list[tuple[VirtualRobstrideMotor, Frame]] = []
            with self._lock:
                if msg is not None and msg.is_extended_id and not (msg.is_error_frame or msg.is_remote_frame):
                    self.frames_received += 1
                    motor = self._by_id.get(msg.arbitration_id & 0xFF)  # a request's target is the motor id
                    if motor is not None and not motor.silent:
                        try:
                            outgoing += [(motor, f) for f in motor.handle(msg.arbitration_id, bytes(msg.data), now)]
                        except ProtocolError:
                            pass  # a real motor ignores a frame it cannot parse
                        except Exception as err:  # noqa: BLE001 - keep serving; tests assert this list stays empty
                            self.errors.append(f"{motor.spec.label}: {type(err).__name__}: {err}")
                for motor in self.motors.values():
                    if not motor.silent:
                        outgoing += [(motor, f) for f in motor.due(now)]
                sends = []
                for motor, frame in outgoing:
                    if self._rng.random() < motor.drop:
                        continue
                    if self._rng.random() < motor.delay:
                        heapq.heappush(delayed, (now + motor.delay_s, next(order), frame))
                    else:
                        sends.append(frame)
            while delayed and delayed[0][0] <= now:
                sends.append(heapq.heappop(delayed)[2])
            for frame in sends:
                self._send(bus, frame)

    @staticmethod
    def _send(bus: can.BusABC, frame: Frame) -> None:
        try:
            bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=True), timeout=0.05)
        except can.CanError:
            pass  # the host's side went away; nothing on the motor side to do about it
