"""The DIYRobot over CAN as the chunk executor's Robot: ``read_state``, ``read_images``, ``send_targets``, ``close``.

    robot = CanRobot.open("can0", control_hz=20)      # or "virtual": the table's virtual motors (firmware_bridge.rehearsal.robot)
    q = robot.read_state()                             # (14,) JOINT_NAMES order, newest feedback (held motors not included)
    images = robot.read_images()                       # fresh camera frames only
    robot.send_targets(targets)                        # returns once the targets went out (one control period)
    robot.close()                                      # park at a safe speed, then disable

A control thread owns the MotorBus and runs one request/response cycle per
control period on the newest target, so the motors are commanded while the
policy computes (a slow chunk never lets their TIMEOUT fire). If no new target
arrives for ``max_hold_s`` the thread parks and stops: a hung loop must not
hold the arm forever. A watchdog trip (the bridge is already in its safe
state) is raised from the next call as ``SafeStateError``.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from firmware_bridge.bus import JointState, MotorBus
from firmware_bridge.calibration import Calibration, apply_calibration
from firmware_bridge.errors import BridgeError
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.errors import RobotMismatchError
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.robot.camera import Camera, CameraRig, open_source
from kinrt_edge.robot.motor_limits import load_motor_table

if TYPE_CHECKING:
    from firmware_bridge.rehearsal.robot import VirtualRobot

VIRTUAL = "virtual"
VIRTUAL_CHANNEL = "kinrt-virtual-robot"
_virtual_robots = itertools.count()  # each virtual robot gets its own channel
TRACE_STEPS = 72_000  # an hour at 20 Hz


def start_virtual_robot(table: MotorTable) -> VirtualRobot:
    """The virtual motors of ``table`` (uncalibrated: each at its true rest pose), started on a channel unique to them."""
    # The one door from the robot path into the rehearsal (`--robot virtual`): imported here, never by the real robot.
    from firmware_bridge.rehearsal.operator import power_on_positions
    from firmware_bridge.rehearsal.robot import VirtualRobot

    # The virtual motors share this process's CPU and GIL with the policy: give their replies the
    # slack a busy Python process needs; the watchdog rules themselves stay those of the table.
    table = dataclasses.replace(
        table,
        motor_timeout_ms=max(table.motor_timeout_ms, 1000.0),
        bridge=dataclasses.replace(table.bridge, max_feedback_age_ms=max(table.bridge.max_feedback_age_ms, 1000.0)),
    )
    channel = f"{VIRTUAL_CHANNEL}-{next(_virtual_robots)}"
    # Every family the table names; robstride_at over a pty cable. A table that needs calibration gets motors whose
    # true zeros are not its placeholders (firmware_bridge.rehearsal.operator), so only a calibration reads them right.
    positions = power_on_positions(table) if table.calibration_required else None  # None: each at the table's rest
    return VirtualRobot(table, channel, motor_positions=positions).start()


class CanRobot:
    joint_names = JOINT_NAMES

    def __init__(self, bus: MotorBus, cameras: CameraRig, *, firmware: VirtualRobot | None = None, max_hold_s: float = 2.0):
        self.bus, self.cameras, self.firmware = bus, cameras, firmware
        # The policy's 14 joints within the table's motors; held motors (base, lift) keep the bus's fixed setpoints.
        self._policy = np.array([i for i, m in enumerate(bus.motors) if m.role == "joint"])
        self.camera_names = tuple(cameras.cameras)
        self.control_hz = 1.0 / bus.period_s
        self.max_hold_s = max_hold_s
        self.limited: Counter[str] = Counter()  # bridge-side interventions by joint
        self._state: JointState = bus.state()
        self._target = bus.setpoints.copy()
        self._queued = self._sent = 0  # target sequence numbers
        self._last_target_at = time.monotonic()
        self._error: BaseException | None = None
        self._closing = threading.Event()
        self._close_reason = "shutdown"
        settings = bus.settings
        self._longest_cycle_s = settings.park_timeout_s + settings.damping_s + 10 * bus.reply_timeout_s + 5.0
        # What went out and what was measured then, for the episode's trace (bounded: a long run keeps its newest hour).
        self._trace: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=TRACE_STEPS)
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._control, name="can-robot-control", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        robot: str,
        *,
        motors: str | Path | MotorTable | None = None,
        can_interface: str = "socketcan",
        bitrate: int | None = None,
        control_hz: float = 20.0,
        dry_run: bool = False,
        cameras: dict[str, int | str] | None = None,
        image_size: int = 224,
        max_image_age_s: float = 0.2,
        max_hold_s: float = 2.0,
        calibration: Calibration | None = None,
    ) -> CanRobot:
        """Open ``robot`` (a CAN channel such as ``can0``, or ``virtual``), enable it safely and start its cameras.

        ``motors`` is a motor table (a file, or one already loaded; default: the shipped one), refused unless
        it fits the URDF (:mod:`kinrt_edge.robot.motor_limits`). ``cameras`` maps camera names to sources
        (device index, video file, image folder, ``synthetic``); the default is devices 0, 1, 2 on hardware
        and synthetic frames on ``virtual``. ``calibration`` is applied to the table (on ``virtual``, after its
        motors are made from the uncalibrated table: the calibration reads them, it does not move them).
        """
        # Before any bus, firmware or camera exists: a table wider than the URDF never reaches a motor.
        table = load_motor_table(motors)
        # Inside the table's limits by construction (so inside the URDF's); refused here, before anything opens.
        calibrated = None if calibration is None else apply_calibration(table, calibration)
        virtual = robot == VIRTUAL
        if cameras is None:
            cameras = {name: ("synthetic" if virtual else i) for i, name in enumerate(CAMERA_NAMES)}
        period = 1.0 / control_hz
        firmware = None
        if virtual:
            firmware = start_virtual_robot(table)
            table = firmware.table
            if calibrated is not None:  # the calibrated motors on the virtual robot's channels
                table = dataclasses.replace(table, motors=calibrated.motors, calibration=calibrated.calibration)
            channel = firmware.channel
            bus = MotorBus(table, channel, interface="virtual", period_s=period, reply_timeout_s=max(period, 0.25), dry_run=dry_run)
        else:
            table = calibrated or table
            bus = MotorBus(table, robot, interface=can_interface, bitrate=bitrate, period_s=period, dry_run=dry_run)
        rig = None
        try:
            rig = CameraRig(
                {name: Camera(name, open_source(spec, size=image_size, tint=i)) for i, (name, spec) in enumerate(cameras.items())},
                max_age_s=max_image_age_s,
            ).start()
            rig.wait_ready()
            bus.open()
            bus.enable()
            return cls(bus, rig, firmware=firmware, max_hold_s=max_hold_s)
        except BaseException:
            bus.close("start-up failed")
            if rig is not None:
                rig.close()
            if firmware is not None:
                firmware.stop()
            raise

    # --- the Robot interface ------------------------------------------------------------------------------

    def read_state(self) -> np.ndarray:
        self._raise_if_stopped()
        with self._cv:
            return self._state.positions[self._policy]

    def read_images(self) -> dict[str, np.ndarray]:
        return self.cameras.read_images()

    def send_targets(self, targets) -> None:
        """Hand the control thread the next (14,) targets and wait until they went out."""
        targets = np.array(targets, dtype=float)
        if targets.shape != (len(JOINT_NAMES),):
            raise RobotMismatchError(f"targets must have shape ({len(JOINT_NAMES)},) in JOINT_NAMES order, got {targets.shape}")
        with self._cv:
            self._raise_if_stopped()
            full = self.bus.setpoints.copy()  # held motors' entries: their fixed setpoints
            full[self._policy] = targets
            self._target = full
            self._queued += 1
            wanted = self._queued
            self._last_target_at = time.monotonic()
            # Normally one period; after a trip the thread first damps and disables (bounded by the table).
            deadline = self._last_target_at + self._longest_cycle_s
            while self._sent < wanted and self._error is None and self._thread.is_alive():
                if not self._cv.wait(timeout=max(0.0, deadline - time.monotonic())):
                    raise BridgeError("the robot's control thread stopped answering")
        self._raise_if_stopped()
        with self._cv:
            self._trace.append((targets, self._state.positions[self._policy]))

    def take_trace(self) -> dict[str, np.ndarray]:
        """The (n, 14) targets sent since the last call and the (n, 14) positions measured as each went out."""
        with self._cv:
            trace, self._trace = list(self._trace), deque(maxlen=TRACE_STEPS)
        empty = np.empty((0, len(JOINT_NAMES)))
        return {
            "targets": np.array([t for t, _ in trace]) if trace else empty,
            "measured": np.array([q for _, q in trace]) if trace else empty,
        }

    def close(self, reason: str = "shutdown") -> None:
        """Stop the control thread (it parks, or damps after a fault, then disables), then the cameras."""
        self._close_reason = reason
        self._closing.set()
        with self._cv:
            self._cv.notify_all()
        self._thread.join(timeout=self._longest_cycle_s)
        self.cameras.close()
        if self.firmware is not None:
            self.firmware.stop()

    def __enter__(self) -> CanRobot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- reporting ----------------------------------------------------------------------------------------

    def summary(self) -> dict:
        """What the bridge did, for the episode summary."""
        report = self.bus.report
        return {
            "robot": self.bus.channel,
            "interface": self.bus.interface,
            "channels": {ch: {"interface": interface, "device": device} for ch, (interface, device) in self.bus.channels.items()},
            "dry_run": self.bus.dry_run,
            "control_hz": self.control_hz,
            "cycles": self.bus.cycle,
            "frames_sent": self.bus.frames_sent,
            "bridge_limited": dict(self.limited),
            "trip": None if self.bus.trip is None else str(self.bus.trip),
            "shutdown": None
            if report is None
            else {
                "reason": report.reason,
                "parked": report.parked,
                "damped": report.damped,
                "done": report.done,
                "unanswered": list(report.unanswered),
            },
            "camera_frames": {n: c.frames_captured for n, c in self.cameras.cameras.items()},
            "camera_refused_stale": dict(self.cameras.refused),
        }

    # --- the control thread -------------------------------------------------------------------------------

    def _raise_if_stopped(self) -> None:
        if self._error is not None:
            raise self._error
        if not self._thread.is_alive() or self._closing.is_set():
            raise BridgeError("the robot is closed")

    def _control(self) -> None:
        reason = None
        try:
            while not self._closing.is_set():
                with self._cv:  # take the newest target as late as the period allows
                    self._cv.wait_for(
                        lambda: self._queued > self._sent or self._closing.is_set(),
                        timeout=max(0.0, self.bus.next_cycle_at - time.monotonic()),
                    )
                    target, sequence = self._target, self._queued
                    idle = time.monotonic() - self._last_target_at
                if idle > self.max_hold_s:
                    reason = f"no target from the control loop for {idle:.1f} s"
                    raise BridgeError(f"robot parked: {reason}")
                result = self.bus.command(target)
                with self._cv:
                    self._state = result.state
                    self._sent = sequence
                    self.limited.update(joint for joint, _ in result.limited)
                    self._cv.notify_all()
        except BaseException as err:  # noqa: BLE001 - handed to the caller's thread
            self._error = err
            reason = str(err)
        finally:
            try:
                self.bus.close(reason or self._close_reason)  # park, or nothing more after a trip (already safe)
            finally:
                with self._cv:
                    self._cv.notify_all()
