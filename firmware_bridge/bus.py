"""The bus driver: one object owning safe enable, request/response cycles, limits, watchdog and shutdown.

::

    with MotorBus(table, "can0", interface="socketcan", period_s=0.01) as robot:  # registers checked, TIMEOUT set
    # (a table's [channels.NAME] may open a channel with its own interface and device instead)
        robot.enable()                          # clear error, enable at kp = 0, hold the measured pose, ramp kp
        while running:
            result = robot.command(targets)     # limit, one MIT frame per motor, one reply each, watchdog
    # leaving the block holds, parks at a safe speed, then disables; after a trip it damps, then disables

Every motor is spoken to through its family's ``MotorProtocol`` (``motor_protocol``,
chosen by the table's ``family``): the driver itself knows no frame layout. Every
MIT frame is built by ``_mit_frame``, which refuses any value outside the table's
soft limits, rate limit or gains, or (a calibrated table) outside the range its calibration
saw the motor move through (``measured_min..measured_max``, motor rad): no frame outside
limits leaves the bridge, whatever the caller passes or a file says. Cycles are paced to at most one per
``period_s``, so the per-cycle rate limit is also a bound in wall time.
The motors' own timeout (set at open) disables them if the host stops sending.
A motor whose table ``role`` is "held" (the DIYRobot's base wheels and lift during arm
tasks) is set up, watched, faulted, parked and disabled like the others, but its setpoint
is the pose measured at enable, whatever target the caller passes for it.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum

import can
import numpy as np

from firmware_bridge.errors import BridgeError, MotorSetupError, MotorSilentError, MotorTableError, ProtocolError, SafeStateError
from firmware_bridge.families import protocol_for
from firmware_bridge.motor_protocol import DISABLED, Frame, MotorProtocol, SetupStep, Status, StepKind
from firmware_bridge.motor_table import MotorTable, check_devices
from firmware_bridge.robstride.at_adapter import serial_port_hint
from firmware_bridge.watchdog import Trip, TripKind, Watchdog

log = logging.getLogger("firmware_bridge")

SETUP_TRIES = 3  # rounds of retries for a motor that does not answer at start-up or shutdown
AT_INTERFACE = "robstride_at"
SERIAL_INTERFACES = ("slcan", "serial", "seeedstudio", "robotell")  # python-can interfaces on a serial port (a tty)
PARK_SETTLE_S = 0.5  # parked: each joint within its park tolerance, and too slow to coast past it in this long
MEASURED_SLACK = 1e-9  # motor rad: float round-off of joint -> motor at the edge of the measured range


class Phase(Enum):
    CLOSED = "closed"
    OPEN = "open"  # buses up, registers checked, motors disabled
    ENABLED = "enabled"
    DRY_RUN = "dry-run"  # commands computed and logged, motors never enabled
    OFF = "off"  # shut down (parked or damped, then disabled); a MotorBus is used once


@dataclass(frozen=True)
class JointState:
    positions: np.ndarray  # (n,) joint units, table order
    velocities: np.ndarray  # (n,) joint units/s
    torques: np.ndarray  # (n,) Nm, motor side
    temperatures: np.ndarray  # (n,) rotor deg C
    ages_s: np.ndarray  # (n,) since each motor's last reply
    states: tuple[Status, ...]  # per motor: enabled, mode, named fault bits
    cycle: int


@dataclass(frozen=True)
class CommandResult:
    sent: np.ndarray  # (n,) setpoints that went out, joint units
    state: JointState
    limited: tuple[tuple[str, str], ...]  # (joint, what the bridge changed), one entry per altered target


@dataclass(frozen=True)
class ShutdownReport:
    reason: str
    parked: bool
    damped: bool
    disabled: tuple[str, ...]  # joints whose disable was answered
    unanswered: tuple[str, ...]  # joints that answered no safe-state frame

    @property
    def done(self) -> bool:
        """True only when every frame that carried the stop was sent and answered."""
        return not self.unanswered


class _Tripped(Exception):
    """Carries a Trip out of the exchange to the cycle that handles it."""

    def __init__(self, trip: Trip):
        self.trip = trip


class MotorBus:
    def __init__(
        self,
        table: MotorTable,
        channel: str,
        *,
        interface: str = "socketcan",
        bitrate: int | None = None,
        period_s: float = 0.01,
        reply_timeout_s: float | None = None,
        send_timeout_s: float | None = None,
        dry_run: bool = False,
    ):
        self.table, self.channel, self.interface = table, channel, interface
        self.bitrate = bitrate or table.bitrate
        self.period_s = period_s
        self.reply_timeout_s = period_s if reply_timeout_s is None else reply_timeout_s
        self.send_timeout_s = period_s / 2 if send_timeout_s is None else send_timeout_s
        self.dry_run = dry_run
        self.motors = table.motors
        self.settings = table.bridge
        self.joints = table.joints
        self.labels = tuple(m.label(channel) for m in self.motors)
        self._channel_of = [m.channel or channel for m in self.motors]
        # Each channel opens with its own interface and device where the table names them ([channels.NAME]).
        specs = {ch: table.channel(ch) for ch in dict.fromkeys(self._channel_of)}
        self.channels: dict[str, tuple[str, str]] = {ch: (s.interface or interface, s.device or ch) for ch, s in specs.items()}
        self._options = {ch: dict(s.options) for ch, s in specs.items()}
        # One physical bus per channel, checked before anything opens: else an id on two channels reaches two motors.
        on_robot = [x.joint for x in table.motors if x.channel is None]
        if on_robot and channel in table.channel_names:
            raise MotorTableError(
                f"{table.source}: the robot channel {channel!r} is also a channel of the table, so {', '.join(on_robot)} (no "
                f"channel) and the motors of channel {channel!r} would share one bus unchecked; open the robot on another channel"
            )
        check_devices({ch: device for ch, (_, device) in self.channels.items()}, table.source)
        self._proto: list[MotorProtocol] = [protocol_for(m.family) for m in self.motors]
        self._by_reply = {(ch, p.family, p.reply_key(m)): i for i, (ch, m, p) in enumerate(zip(self._channel_of, self.motors, self._proto))}
        self._families_on = {
            ch: tuple({p.family: p for c, p in zip(self._channel_of, self._proto) if c == ch}.values()) for ch in self._channel_of
        }
        m = self.motors
        self._lower = np.array([x.lower for x in m])
        self._upper = np.array([x.upper for x in m])
        # The range each calibrated motor was seen moving through, in joint units: a second bound that no edited
        # table or calibration can widen. _lo/_hi: both bounds together, what every setpoint is clipped to.
        seen = np.array([_measured_joint_range(x) for x in m]).reshape(len(m), 2)
        self._seen_lo, self._seen_hi = seen[:, 0], seen[:, 1]
        self._lo, self._hi = np.maximum(self._lower, self._seen_lo), np.minimum(self._upper, self._seen_hi)
        for i in np.flatnonzero(self._lo > self._hi):
            raise MotorTableError(
                f"{table.source}: {m[i].joint}: the soft limits [{m[i].lower:g}, {m[i].upper:g}] lie outside the measured range "
                f"{_measured(m[i])} of its calibration ({table.calibration}): calibrate the robot again"
            )
        self._rest = np.clip(np.array([x.rest for x in m]), self._lo, self._hi)
        self._max_step = np.array([x.max_velocity for x in m]) * period_s
        self._kp = np.array([x.kp for x in m])
        self._kd = np.array([x.kd for x in m])
        self._scale = np.array([x.scale for x in m])
        self._held = np.array([x.role == "held" for x in m])  # held still at their pose at enable, whatever the target
        n = len(m)
        self.phase = Phase.CLOSED
        self.trip: Trip | None = None
        self.report: ShutdownReport | None = None
        self.cycle = 0
        self.setpoints = self._rest.copy()  # replaced by the measured pose at enable
        self.positions = np.full(n, np.nan)
        self.velocities = np.zeros(n)
        self.torques = np.zeros(n)
        self.temperatures = np.zeros(n)
        self.states: list[Status] = [DISABLED] * n
        self._reported: list[frozenset[str]] = [frozenset()] * n  # faults sent unasked (fault reports), until cleared
        self.frames_sent = 0
        self.error_frames = 0
        self.dry_run_frames: dict[str, Frame] = {}  # the frames a dry run would have sent last cycle
        self.warnings: list[str] = []  # what a dry run found but did not refuse (an uncalibrated table)
        tolerated = (self.settings.max_missed_replies + 1) * period_s + self.reply_timeout_s
        max_age_s = max(self.settings.max_feedback_age_ms * 1e-3, tolerated)
        self.watchdog = Watchdog(self.motors, self.settings, self.labels, time.monotonic(), max_age_s)
        self._buses: dict[str, can.BusABC] = {}
        self._tick = -math.inf

    # --- lifecycle ----------------------------------------------------------------------------------------

    def open(self) -> MotorBus:
        """Open the CAN channels, check each motor's mapping registers, set its TIMEOUT and MIT mode."""
        if self.phase is not Phase.CLOSED:
            raise BridgeError(f"this MotorBus is {self.phase.value}; make a new one to open again")
        for ch, (interface, device) in self.channels.items():
            try:
                self._buses[ch] = can.Bus(interface=interface, channel=device, bitrate=self.bitrate, **self._options[ch])
            except (can.CanError, OSError, ValueError) as err:
                self._close_buses()
                where = f"{ch!r}" if device == ch else f"{ch!r} ({device})"
                raise MotorSetupError(
                    f"cannot open CAN channel {where} with interface {interface!r}: {err}{_open_hint(interface, device, self.bitrate)}"
                ) from None
        self.phase = Phase.OPEN
        try:
            self._configure()
        except BaseException:
            self.close()
            raise
        return self

    def close(self, reason: str = "shutdown") -> ShutdownReport | None:
        """Shut down if enabled (park, or damp, then disable) and close the CAN channels."""
        try:
            if self.phase in (Phase.ENABLED, Phase.DRY_RUN, Phase.OPEN):
                self.shutdown(reason)
        finally:
            self._close_buses()
        return self.report

    def __enter__(self) -> MotorBus:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            reason = "shutdown"
        elif issubclass(exc_type, KeyboardInterrupt):
            reason = "interrupted (Ctrl-C)"
        else:
            reason = f"{exc_type.__name__}: {exc}"
        self.close(reason)

    @property
    def can_buses(self) -> dict[str, can.BusABC]:
        """The open python-can buses by channel (for diagnostics; the bridge owns them)."""
        return dict(self._buses)

    def _close_buses(self) -> None:
        for bus in self._buses.values():
            bus.shutdown()
        self._buses.clear()

    # --- start-up -----------------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Each motor's start-up steps (its family's), in rounds across motors: step k of every motor, then k + 1."""
        plans = [list(p.setup(m, self.table)) for m, p in zip(self.motors, self._proto)]
        for k in range(max(map(len, plans), default=0)):
            steps = {i: plan[k] for i, plan in enumerate(plans) if k < len(plan)}
            for group in _same_step(steps):
                self._setup_round(group)

    def _setup_round(self, steps: dict[int, SetupStep]) -> None:
        def refuse(i: int, got) -> None:
            raise MotorSetupError(steps[i].mismatch(self.labels[i], got))

        kind = next(iter(steps.values())).kind
        if kind is StepKind.WRITE:
            for i, got in self._param_round(steps, write=True).items():
                if got != steps[i].value:
                    refuse(i, got)
            return
        if kind is StepKind.SET:
            step = next(iter(steps.values()))
            self._feedback_round(
                lambda i: self._proto[i].write_param(self.motors[i], steps[i].param, steps[i].value), f"{step.name} write", only=set(steps)
            )
        read = self._param_round(steps, write=False)
        if kind in (StepKind.CHECK, StepKind.SET):
            for i, got in read.items():
                if not math.isclose(got, steps[i].value, rel_tol=steps[i].rel_tol):
                    refuse(i, got)
            return
        other = {i: steps[i] for i, got in read.items() if got != steps[i].value}  # ENSURE: write only where it differs
        if other:
            for i, got in self._param_round(other, write=True).items():
                if got != steps[i].value:
                    refuse(i, got)

    def enable(self) -> JointState:
        """Clear errors, enable at kp = 0 (damping only), read the measured pose, hold it, ramp kp up.

        Refuses (MotorSilentError) when a motor does not answer, and (MotorSetupError)
        when a motor is latched in a fault or sits outside its soft limits.
        A dry-run bus only reads the pose (its family's state request: a Damiao register refresh,
        a RobStride stop): it clears and enables nothing.
        """
        if self.phase is not Phase.OPEN:
            raise BridgeError(f"enable() needs an open bus, this one is {self.phase.value}")
        try:
            if self.uncalibrated and not self.dry_run:  # placeholder zeros: a joint could be anywhere, never enable
                raise MotorSetupError(
                    f"{self.table.source} needs a calibration before its motors may be enabled (its zero offsets are placeholders) "
                    "and none is applied: make one with kinrt-edge calibrate --robot ROBOT --motors TABLE -o FILE, then run with "
                    "--calibration FILE (a dry run works without one)"
                )
            if self.dry_run:  # read the state, change nothing
                self._feedback_round(lambda i: self._proto[i].request_state(self.motors[i]), "state refresh")
            else:
                self._feedback_round(lambda i: self._proto[i].clear_faults(self.motors[i]), "clear_error")
                self._reported = [frozenset()] * len(self.motors)
            faulted = [f"{self.labels[i]} ({s.name})" for i, s in enumerate(self.states) if s.is_fault]
            if faulted:
                raise MotorSetupError(f"motors in a fault: {', '.join(faulted)}; let them cool, check supply and load, then retry")
            self._check_inside_limits(warn_only=self.dry_run and self.uncalibrated)
            if self.dry_run:
                self.setpoints = self.positions.copy()
                self.phase = Phase.DRY_RUN
                return self.state()
            self.phase = Phase.ENABLED  # from here on, any exit disables the motors
            self._feedback_round(lambda i: self._proto[i].enable(self.motors[i]), "enable")
            refused = [self.labels[i] for i, s in enumerate(self.states) if not s.enabled or s.is_fault]
            if refused:
                raise MotorSetupError(f"motors did not enable: {', '.join(refused)}")
            # kp = 0: no spring toward any setpoint, only damping (kd) so the arm cannot drop while we read it.
            zeros = np.zeros(len(self.motors))
            self._cycle(np.clip(self.positions, self._lo, self._hi), zeros, zeros, self._kd, track=False)
            self._check_inside_limits()
            self.setpoints = np.clip(self.positions, self._lo, self._hi)
            self._rest = np.where(self._held, self.setpoints, self._rest)  # parking leaves a held motor where it is held
            ramp = max(1, math.ceil(self.settings.enable_ramp_s / self.period_s))
            for k in range(1, ramp + 1):
                self._cycle(self.setpoints, zeros, self._kp * (k / ramp), self._kd, track=False)
        except MotorSetupError:
            if self.phase is Phase.ENABLED:
                self.report = self._disable_all("enable refused")
            self.phase = Phase.OFF
            raise
        return self.state()

    @property
    def uncalibrated(self) -> bool:
        """The table needs a calibration and has none applied: its joint positions are not to be trusted."""
        return self.table.calibration_required and self.table.calibration is None

    def read_passive(self) -> dict[str, float]:
        """Raw motor positions (motor rad, by joint) of an open, never-enabled bus, for calibration: one state request
        per motor (a RobStride stop, a Damiao register refresh), no limit check; raises naming a silent motor."""
        if self.phase is not Phase.OPEN:
            raise BridgeError(f"read_passive() needs an open bus that was never enabled, this one is {self.phase.value}")
        self._pace()
        self._feedback_round(lambda i: self._proto[i].request_state(self.motors[i]), "state request")
        return {m.joint: m.to_motor(q) for m, q in zip(self.motors, self.positions)}

    def _check_inside_limits(self, warn_only: bool = False) -> None:
        outside = [
            f"{self.labels[i]} at {q:.3f} (soft limits [{self._lower[i]:g}, {self._upper[i]:g}]"
            + (f", measured range {_measured(self.motors[i])}" if self.motors[i].measured_min is not None else "")
            + ")"
            for i, q in enumerate(self.positions)
            if not self._lo[i] <= q <= self._hi[i]
        ]
        if outside and warn_only:  # a dry run of an uncalibrated table: report, there is nothing to enable
            self.warnings.append(f"uncalibrated joints outside their soft limits: {'; '.join(outside)}")
            log.warning("%s", self.warnings[-1])
            return
        if outside:
            raise MotorSetupError(
                f"joints outside their soft limits: {'; '.join(outside)}. The motors stay disabled: move the joints inside "
                f"by hand, or fix zero_offset / direction in {self.table.source}"
            )

    # --- control ------------------------------------------------------------------------------------------

    def command(self, targets) -> CommandResult:
        """One control cycle toward ``targets`` (joint units, table order), limited to the table's soft limits and rate."""
        if self.trip is not None:
            raise SafeStateError(self.trip)
        if self.phase not in (Phase.ENABLED, Phase.DRY_RUN):
            raise BridgeError(f"command() needs an enabled bus, this one is {self.phase.value}: call enable() first")
        q, v, limited = self._limit(targets)
        if self.phase is Phase.DRY_RUN:
            self.dry_run_frames = {self.joints[i]: self._mit_frame(i, q[i], v[i], self._kp[i], self._kd[i]) for i in range(len(q))}
            log.info("dry run cycle %d: setpoints %s", self.cycle + 1, np.array2string(q, precision=4))
            self._refresh()
        else:
            self._cycle(q, v, self._kp, self._kd, track=True)
        self.setpoints = q
        return CommandResult(q.copy(), self.state(), limited)

    def hold(self) -> CommandResult:
        return self.command(self.setpoints)

    def state(self) -> JointState:
        return JointState(
            positions=self.positions.copy(),
            velocities=self.velocities.copy(),
            torques=self.torques.copy(),
            temperatures=self.temperatures.copy(),
            ages_s=np.array(self.watchdog.ages(time.monotonic())),
            states=tuple(self.states),
            cycle=self.cycle,
        )

    def _limit(self, targets) -> tuple[np.ndarray, np.ndarray, tuple[tuple[str, str], ...]]:
        """Soft limits then rate limit, from the last setpoint; non-finite targets hold."""
        try:
            t = np.array(targets, dtype=float)
        except (TypeError, ValueError) as err:
            raise BridgeError(f"joint targets must be numbers: {err}") from None
        if t.shape != self.setpoints.shape:
            raise BridgeError(
                f"expected {len(self.joints)} joint targets in the table's order ({', '.join(self.joints)}), got shape {t.shape}"
            )
        why: list[tuple[str, str]] = []
        # A held motor's setpoint is fixed at enable (its own kp/kd: a position hold, or with kp = 0 zero speed).
        ignored = self._held & ~(t == self.setpoints)
        t[self._held] = self.setpoints[self._held]
        why += [(self.joints[i], "held motor: target ignored") for i in np.flatnonzero(ignored)]
        bad = ~np.isfinite(t)
        t[bad] = self.setpoints[bad]
        why += [(self.joints[i], "not finite: held") for i in np.flatnonzero(bad)]
        clipped = np.clip(t, self._lower, self._upper)
        why += [
            (self.joints[i], f"{t[i]:g} outside [{self._lower[i]:g}, {self._upper[i]:g}]: clamped") for i in np.flatnonzero(clipped != t)
        ]
        inside = np.clip(clipped, self._seen_lo, self._seen_hi)
        why += [
            (
                self.joints[i],
                f"{clipped[i]:g} outside the measured range {_measured(self.motors[i])} = joint [{self._seen_lo[i]:g}, "
                f"{self._seen_hi[i]:g}]: clamped",
            )
            for i in np.flatnonzero(inside != clipped)
        ]
        clipped = inside
        wanted = clipped - self.setpoints
        step = np.clip(wanted, -self._max_step, self._max_step)
        # Report only real cuts, not the float slack of a target planned exactly at the limit.
        why += [(self.joints[i], "faster than max_velocity: rate-limited") for i in np.flatnonzero(np.abs(step - wanted) > 1e-9)]
        q = np.clip(self.setpoints + step, self._lo, self._hi)
        merged: dict[str, list[str]] = {}
        for joint, reason in why:
            merged.setdefault(joint, []).append(reason)
        limited = tuple((joint, "; ".join(reasons)) for joint, reasons in merged.items())
        if limited:
            log.debug("limited: %s", limited)
        return q, step / self.period_s, limited

    def _mit_frame(self, i: int, q: float, v: float, kp: float, kd: float) -> Frame:
        """The last line of defence: refuse to build any frame outside the table's limits or the measured range."""
        m = self.motors[i]
        ok = (
            math.isfinite(q)
            and m.lower <= q <= m.upper
            and (m.measured_min is None or m.measured_min - MEASURED_SLACK <= m.to_motor(q) <= m.measured_max + MEASURED_SLACK)
            and abs(v) <= m.max_velocity * (1 + 1e-9)
            and 0.0 <= kp <= m.kp
            and 0.0 <= kd <= max(m.kd, self.settings.damping_kd)
        )
        if not ok:
            raise BridgeError(
                f"refusing to send {m.joint} q={q!r} v={v!r} kp={kp!r} kd={kd!r}: outside the table's limits or the measured range"
            )
        v = max(-m.max_velocity, min(m.max_velocity, v))
        return self._proto[i].mit(m, m.to_motor(q), m.velocity_to_motor(v), kp, kd, 0.0)

    def _cycle(self, q, v, kp, kd, *, track: bool) -> None:
        """Send one MIT frame per motor, read the replies, let the watchdog judge; trip -> safe state."""
        frames = {i: self._mit_frame(i, q[i], v[i], kp[i], kd[i]) for i in range(len(self.motors))}
        self._pace()
        self.cycle += 1
        try:
            answered = self._exchange(frames, self._on_feedback)
            errors = (self.positions - q) * self._scale if track else None  # motor rad
            trip = self.watchdog.end_cycle(self.cycle, time.monotonic(), answered, self.states, errors, expect_enabled=True)
        except _Tripped as tripped:
            trip = tripped.trip
        if trip is not None:
            self._fail_safe(trip)

    def _refresh(self) -> None:
        """A dry-run cycle: ask every motor for its state without commanding it."""
        frames = {i: p.request_state(m) for i, (m, p) in enumerate(zip(self.motors, self._proto))}
        self._pace()
        self.cycle += 1
        try:
            answered = self._exchange(frames, self._on_feedback)
            trip = self.watchdog.end_cycle(self.cycle, time.monotonic(), answered, self.states, None, expect_enabled=False)
        except _Tripped as tripped:
            trip = tripped.trip
        if trip is not None:
            self.trip, self.phase = trip, Phase.OFF
            self.report = ShutdownReport(f"watchdog: {trip}", False, False, (), ())
            raise SafeStateError(trip)

    @property
    def next_cycle_at(self) -> float:
        """The earliest ``time.monotonic()`` at which the next cycle may start (cycles are paced to ``period_s``)."""
        return self._tick + self.period_s

    def _pace(self) -> None:
        wait = self._tick + self.period_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._tick = time.monotonic()

    # --- safe state and shutdown --------------------------------------------------------------------------

    def _fail_safe(self, trip: Trip) -> None:
        self.trip = Trip(trip.kind, trip.detail, trip.joint, self.cycle)
        log.error("watchdog tripped: %s", self.trip)
        self.report = self._damp_and_disable(f"watchdog: {self.trip}")
        raise SafeStateError(self.trip)

    def estop(self) -> ShutdownReport:
        """Damp every motor now (kp = 0, kd > 0), then disable; ``done`` only once every frame was answered."""
        return self.shutdown("e-stop", park=False)

    def shutdown(self, reason: str = "shutdown", park: bool = True) -> ShutdownReport:
        """Hold, park at a safe speed to the rest pose, then disable; damp instead when parking is impossible."""
        if self.phase is Phase.OFF:
            return self.report
        if self.phase is not Phase.ENABLED:  # nothing was enabled
            self.phase = Phase.OFF
            self.report = ShutdownReport(reason, False, False, (), ())
            return self.report
        log.info("shutting down (%s)", reason)
        if park:
            try:
                if self._park():
                    self.report = self._disable_all(reason, parked=True)
                    return self.report
                reason += "; parking timed out"
            except SafeStateError:
                return self.report  # the watchdog already damped and disabled
        self.report = self._damp_and_disable(reason)
        return self.report

    def _park(self) -> bool:
        speed_step = self.settings.park_speed * self._max_step
        tolerance = np.array([m.park_tolerance for m in self.motors])
        deadline = time.monotonic() + self.settings.park_timeout_s
        while time.monotonic() < deadline:
            gap = self._rest - self.setpoints
            q = np.where(np.abs(gap) <= speed_step, self._rest, self.setpoints + np.clip(gap, -speed_step, speed_step))
            self._cycle(q, (q - self.setpoints) / self.period_s, self._kp, self._kd, track=True)
            self.setpoints = q
            # Still as well as there: a joint disabled while it moves coasts on (a RobStride arm in reset mode has no brake).
            near = np.abs(self.positions - self._rest) * self._scale <= tolerance
            still = np.abs(self.velocities) * self._scale * PARK_SETTLE_S <= tolerance
            if np.array_equal(q, self._rest) and np.all(near & still):
                return True
        return False

    def _damp_and_disable(self, reason: str) -> ShutdownReport:
        """Damping (kp = 0, kd > 0) for ``damping_s`` so the arm sinks slowly instead of falling, then disable."""
        n = len(self.motors)
        kd = np.full(n, self.settings.damping_kd)
        zeros = np.zeros(n)
        answered_any: set[int] = set()
        end = time.monotonic() + self.settings.damping_s
        dead: set[str] = set()
        first = True
        while True:
            hold = np.clip(np.where(np.isfinite(self.positions), self.positions, self.setpoints), self._lo, self._hi)
            frames = {i: self._mit_frame(i, hold[i], zeros[i], 0.0, kd[i]) for i in range(n)}
            if not first:  # the first damping frames go out at once, in the cycle that tripped
                self._pace()
            first = False
            self.cycle += 1
            answered_any |= self._exchange(frames, self._on_feedback, dead=dead)
            if time.monotonic() >= end or len(dead) == len(self._buses):
                break
        report = self._disable_all(reason, dead=dead)
        missing = tuple(j for i, j in enumerate(self.joints) if i not in answered_any and j not in report.disabled)
        return ShutdownReport(
            reason, False, True, report.disabled, tuple(sorted(set(report.unanswered) | set(missing), key=self.joints.index))
        )

    def _disable_all(self, reason: str, *, parked: bool = False, dead: set[str] | None = None) -> ShutdownReport:
        dead = set() if dead is None else dead
        answered = self._feedback_round(lambda i: self._proto[i].disable(self.motors[i]), "disable", strict=False, dead=dead)
        self.phase = Phase.OFF
        disabled = tuple(self.joints[i] for i in sorted(answered) if not self.states[i].enabled)
        unanswered = tuple(j for j in self.joints if j not in disabled)
        if unanswered:
            log.error("no disable confirmation from: %s", ", ".join(unanswered))
        return ShutdownReport(reason, parked, False, disabled, unanswered)

    # --- exchanges ----------------------------------------------------------------------------------------

    def _feedback_round(
        self, make: Callable, what: str, strict: bool = True, dead: set[str] | None = None, only: set[int] | None = None
    ) -> set[int]:
        """Send ``make(i)`` to every motor i (or ``only`` these), retrying the silent ones; strict: raise naming who stayed silent."""
        targets = set(range(len(self.motors))) if only is None else only
        answered: set[int] = set()
        for _ in range(SETUP_TRIES):
            missing = [i for i in sorted(targets) if i not in answered]
            if not missing:
                break
            frames = {i: make(i) for i in missing}
            try:
                answered |= self._exchange(frames, self._on_feedback, dead=dead)
            except _Tripped as tripped:
                raise MotorSetupError(f"{what} failed: {tripped.trip}") from None
        if strict:
            self._raise_silent(answered | (set(range(len(self.motors))) - targets), what)
        return answered

    def _param_round(self, steps: dict[int, SetupStep], *, write: bool) -> dict[int, int | float]:
        """Read (or write) each motor's step parameter, retrying the silent ones; raise naming who stayed silent."""
        replies: dict[int, int | float] = {}

        def take(i: int, msg: can.Message) -> bool:
            value = self._proto[i].param_reply(self.motors[i], msg.arbitration_id, msg.data, steps[i].param, write)
            if value is None:
                return False
            replies[i] = value
            return True

        def frame(i: int) -> Frame:
            p, m, step = self._proto[i], self.motors[i], steps[i]
            return p.write_param(m, step.param, step.value) if write else p.read_param(m, step.param)

        what = f"{next(iter(steps.values())).name} register {'write' if write else 'read'}"
        for _ in range(SETUP_TRIES):
            missing = set(steps) - set(replies)
            if not missing:
                break
            try:
                self._exchange({i: frame(i) for i in sorted(missing)}, take)
            except _Tripped as tripped:
                raise MotorSetupError(f"{what} failed: {tripped.trip}") from None
        self._raise_silent(set(replies) | (set(range(len(self.motors))) - set(steps)), what)
        return replies

    def _raise_silent(self, answered: set[int], what: str) -> None:
        silent = [i for i in range(len(self.motors)) if i not in answered]
        if silent:
            names = ", ".join(self.labels[i] for i in silent)
            raise MotorSilentError(
                f"no answer to {what} ({SETUP_TRIES} tries) from {names}: check power, CAN wiring and termination, "
                f"and that id / master id match {self.table.source}",
                tuple(self.joints[i] for i in silent),
            )

    def _exchange(self, frames: dict[int, Frame], take: Callable[[int, can.Message], bool], dead: set[str] | None = None) -> set[int]:
        """Send one frame per motor, then read until each has answered or the reply timeout passes.

        With ``dead`` (the safe-state path) failures are tolerated: a channel whose send or
        receive fails is added to ``dead`` and skipped; otherwise they raise ``_Tripped``.
        """
        tolerant = dead is not None
        dead = set() if dead is None else dead
        self._receive(take, None, dead, tolerant)  # what arrived before these requests answers none of them
        sent: set[int] = set()
        for i in self._interleaved(frames):
            frame, ch = frames[i], self._channel_of[i]
            if ch in dead:
                continue
            msg = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=self._proto[i].extended_ids)
            try:
                self._buses[ch].send(msg, timeout=self.send_timeout_s)
            except can.CanError as err:
                if not tolerant:
                    raise _Tripped(Watchdog.can_error(err, f"sending to {self.labels[i]}", self.cycle)) from None
                dead.add(ch)
                continue
            self.frames_sent += 1
            sent.add(i)
        return self._receive(take, sent, dead, tolerant)

    def _interleaved(self, frames: dict[int, Frame]) -> list[int]:
        """The motors in send order: round robin over the channels. An adapter paces its own frames (the AT
        adapter's 3 ms gap), so alternating channels lets those waits overlap: a cycle of two 7-motor arms
        costs one arm's pacing, not both in turn."""
        per_channel: dict[str, list[int]] = {}
        for i in frames:
            per_channel.setdefault(self._channel_of[i], []).append(i)
        return [i for turn in itertools.zip_longest(*per_channel.values()) for i in turn if i is not None]

    def _receive(self, take, expected: set[int] | None, dead: set[str], tolerant: bool) -> set[int]:
        """Route incoming frames until ``expected`` all answered (None: only drain what is queued)."""
        answered: set[int] = set()
        deadline = time.monotonic() + self.reply_timeout_s
        live = [(ch, bus) for ch, bus in self._buses.items() if ch not in dead]
        while live and (expected is None or not expected <= answered):
            timeout = 0.0 if expected is None else max(0.0, deadline - time.monotonic())
            got = None
            for ch, bus in live:
                try:
                    msg = bus.recv(timeout if len(live) == 1 else 0.0)
                except can.CanError as err:
                    if not tolerant:
                        raise _Tripped(Watchdog.can_error(err, f"receiving on {ch}", self.cycle)) from None
                    dead.add(ch)
                    live = [(c, b) for c, b in live if c != ch]
                    break
                if msg is not None:
                    got = (ch, msg)
                    break
            if got is not None:
                i = self._route(*got, tolerant)
                try:
                    took = i is not None and take(i, got[1])
                except _Tripped:
                    if not tolerant:
                        raise
                    took = False  # in the safe state an odd reply changes nothing
                if took and (expected is None or i in expected):
                    answered.add(i)
            elif expected is None or time.monotonic() >= deadline:
                break
            elif len(live) > 1:
                time.sleep(0.0002)  # several channels: poll them in turn
        return answered

    def _route(self, ch: str, msg: can.Message, tolerant: bool) -> int | None:
        if msg.is_error_frame:
            self.error_frames += 1
            trip = Watchdog.error_frame(msg, ch, self.cycle)
            if trip is not None and not tolerant:
                raise _Tripped(trip)
            return None
        for p in self._families_on.get(ch, ()):
            key = p.sender(msg.arbitration_id, msg.is_extended_id)
            if key is not None and (i := self._by_reply.get((ch, p.family, key))) is not None:
                return i
        return None

    def _on_feedback(self, i: int, msg: can.Message) -> bool:
        m = self.motors[i]
        try:
            reported = self._proto[i].fault_report(m, msg.arbitration_id, msg.data)
            if reported is not None:  # not a state reply; the faults trip with the motor's next one
                if reported:
                    log.error("%s reports faults %s", self.labels[i], ", ".join(sorted(reported)))
                self._reported[i] |= reported
                return False
            fb = self._proto[i].feedback(m, msg.arbitration_id, msg.data)
        except ProtocolError as err:
            raise _Tripped(Trip(TripKind.BAD_FRAME, f"{self.labels[i]}: {err}", m.joint, self.cycle)) from None
        self.positions[i] = m.to_joint(fb.position)
        self.velocities[i] = m.velocity_to_joint(fb.velocity)
        self.torques[i] = fb.torque
        self.temperatures[i] = fb.temperature
        status = fb.status
        if self._reported[i]:
            status = replace(status, faults=status.faults | self._reported[i])
        self.states[i] = status
        self.watchdog.replied(i, time.monotonic())
        return True


def _open_hint(interface: str, device: str, bitrate: int) -> str:
    """What to do about a channel that did not open, by kind: a serial adapter is a tty, not a network interface."""
    if interface == AT_INTERFACE:
        return ""  # the adapter's own error already says what to check on its serial port
    if interface in SERIAL_INTERFACES:
        return f"; {serial_port_hint(device)}"
    if interface == "socketcan":
        return f". Bring it up first (sudo ip link set {device} up type can bitrate {bitrate})"
    return ". For a USB adapter name its python-can interface (slcan, pcan, robstride_at, ...)"


def _measured_joint_range(m) -> tuple[float, float]:
    """The range the calibration saw ``m`` move through, in joint units; unbounded when uncalibrated."""
    if m.measured_min is None or m.measured_max is None:
        return (-math.inf, math.inf)
    ends = (m.to_joint(m.measured_min), m.to_joint(m.measured_max))
    return (min(ends), max(ends))


def _measured(m) -> str:
    return f"[{m.measured_min:.4f}, {m.measured_max:.4f}] motor rad"


def _same_step(steps: dict[int, SetupStep]) -> list[dict[int, SetupStep]]:
    """Split one round into groups of motors doing the same kind of step on the same parameter (mixed families)."""
    groups: dict[tuple, dict[int, SetupStep]] = {}
    for i, step in steps.items():
        groups.setdefault((step.kind, step.param, step.name), {})[i] = step
    return list(groups.values())
