"""``kinrt-edge calibrate``: record a robot's rest pose and joint ranges by hand, and write its calibration file.

The bus is opened and configured but no motor is ever enabled: every period each motor is asked
for its state (for RobStride a stop, harmless on a disabled motor) and its raw position (motor rad)
is read. Two steps, as on the DIYRobot's own host:

1. the robot in its rest pose (the table's ``rest``) for ``rest_seconds``: refused if any joint moved
   more than ``REST_STILL_DEG`` (it was not at rest);
2. every joint moved by hand through its full range for ``seconds``, the range seen shown live.

Then ``firmware_bridge.calibration`` turns the readings into the table's values, refuses what it must
(a range under 5 degrees, a rest outside the range), and the file is written atomically; nothing is
written when anything is refused or the operator presses Ctrl-C. ``--robot virtual`` runs the same
steps on virtual motors whose true zeros are not the table's, moved by a virtual operator.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from firmware_bridge.bus import MotorBus
from firmware_bridge.calibration import FORMAT, MIN_RANGE_RAD, Calibration, calibrate, calibrated_motors
from firmware_bridge.errors import CalibrationError
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.outputs import check_output, read_toml
from kinrt_edge.robot.calibration_store import default_calibration_path, robot_table_path
from kinrt_edge.robot.can_robot import VIRTUAL, start_virtual_robot
from kinrt_edge.robot.run import load_robot_table

REST_STILL_DEG = 1.0  # more than this while "at rest" (motor side) and the robot was not at rest


@dataclass(frozen=True)
class CalibrateOptions:
    robot: str  # "diyrobot", a CAN channel, or "virtual"
    motors: Path | None = None  # default: the robot's table (robot_table_path)
    channels: dict[str, str] = field(default_factory=dict)  # --channel NAME=DEVICE
    can_interface: str = "socketcan"
    seconds: float = 20.0  # the sweep by hand
    rest_seconds: float = 2.0  # the rest pose
    output: Path | None = None  # default: the table's default calibration file
    period_s: float = 0.05
    prompt: Callable[[str], object] | None = None  # waits for the operator (press Enter); None: timers only


def run_calibration(options: CalibrateOptions, console: Console | None = None) -> tuple[Path, Calibration]:
    """Record, compute, check and write a calibration; return where it went and what it holds."""
    console = console or Console(stderr=True)
    table = load_robot_table(robot_table_path(options.robot, options.motors), options.channels)
    output = options.output or default_calibration_path(table)
    # Recalibrating replaces the old calibration (no --force: the default place is reused every time); anything
    # else there, the motor table first of all, is refused before a motor is read.
    check_output(output, "a calibration file", is_calibration, force=True, command="kinrt-edge calibrate")
    firmware = operator = bus = None
    try:
        if options.robot == VIRTUAL:
            from firmware_bridge.rehearsal.operator import VirtualOperator  # the rehearsal: `--robot virtual` only

            firmware = start_virtual_robot(table)
            operator = VirtualOperator(firmware, table)
            bus = MotorBus(firmware.table, firmware.channel, interface="virtual", period_s=options.period_s, reply_timeout_s=0.25)
        else:
            bus = MotorBus(table, options.robot, interface=options.can_interface, period_s=options.period_s)
        bus.open()  # configured, never enabled: the motors stay free to move by hand
        console.print(f"calibrating {escape(table.source)} on {escape(options.robot)}: the motors stay disabled throughout")
        console.print("[bold]1. Put the robot in its rest pose[/] (the table's rest) and let go of it.")
        if options.prompt is not None:
            options.prompt("press Enter when the robot is at rest ")
        rest = record_rest(bus, table, options.rest_seconds, source=f"the recording on {options.robot}")
        lowest, highest = _record_ranges(bus, table, options, console, operator)
        calibration = calibrate(table, rest, lowest, highest, source=f"the recording on {options.robot}")
        calibration.write(output)
    finally:
        if bus is not None:
            bus.close("calibration done")
        if firmware is not None:
            firmware.stop()
    motors = f" --motors {options.motors}" if options.motors else ""
    console.print(
        f"\nwrote {escape(str(output))}: run with kinrt-edge run --robot {escape(options.robot)}{escape(motors)} --calibration {escape(str(output))}"
    )
    return output, calibration


def is_calibration(path: Path) -> bool:
    """Whether ``path`` holds a calibration (its top-level fields), even one that no longer passes its checks: a
    hand-edited calibration may still be replaced by a new recording."""
    data = read_toml(path)
    return data is not None and data.get("format") == FORMAT and isinstance(data.get("joint"), list) and "table" in data


def record_rest(bus: MotorBus, table: MotorTable, seconds: float, source: str = "the recording") -> dict[str, float]:
    """Each joint's mean raw position (motor rad) over ``seconds``; refused if one moved (the robot was not at rest)."""
    samples = _read_for(bus, seconds)
    rest = {}
    for m in calibrated_motors(table):
        values = [s[m.joint] for s in samples]
        moved = max(values) - min(values)
        if moved > math.radians(REST_STILL_DEG):
            raise CalibrationError(
                f"{source}: {m.joint}.measured_rest: moved {math.degrees(moved):.1f} degrees while the robot "
                f"should have been at rest (at most {REST_STILL_DEG:g}); put it in its rest pose, let go, and calibrate again"
            )
        rest[m.joint] = sum(values) / len(values)
    return rest


def _record_ranges(bus, table, options, console, operator) -> tuple[dict[str, float], dict[str, float]]:
    console.print(f"[bold]2. Move every joint by hand through its full range[/] ({options.seconds:g} s).")
    if options.prompt is not None:
        options.prompt("press Enter, then move the joints ")
    motors = calibrated_motors(table)
    lowest = {m.joint: math.inf for m in motors}
    highest = {m.joint: -math.inf for m in motors}
    start = time.monotonic()
    with Live(_progress(motors, lowest, highest, 0.0, options.seconds), console=console, refresh_per_second=4) as live:
        elapsed = 0.0
        while elapsed < options.seconds:  # at least one reading, however short the sweep
            if operator is not None:
                operator.at(elapsed / options.seconds)
            positions = bus.read_passive()
            for m in motors:
                lowest[m.joint] = min(lowest[m.joint], positions[m.joint])
                highest[m.joint] = max(highest[m.joint], positions[m.joint])
            live.update(_progress(motors, lowest, highest, elapsed, options.seconds))
            elapsed = time.monotonic() - start
    return lowest, highest


def _read_for(bus: MotorBus, seconds: float) -> list[dict[str, float]]:
    """Raw positions every bus period for ``seconds`` (at least one reading)."""
    samples = [bus.read_passive()]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        samples.append(bus.read_passive())
    return samples


def _progress(motors, lowest: dict, highest: dict, elapsed: float, seconds: float) -> Table:
    table = Table(title=f"range seen, motor side ({elapsed:.0f} of {seconds:g} s)")
    for column in ("joint", "min deg", "max deg", "width deg", ""):
        table.add_column(column, justify="left" if column == "joint" else "right")
    for m in motors:
        lo, hi = lowest[m.joint], highest[m.joint]
        if not math.isfinite(lo):
            table.add_row(m.joint, "-", "-", "-", "")
            continue
        width = hi - lo
        table.add_row(
            m.joint,
            f"{math.degrees(lo):.1f}",
            f"{math.degrees(hi):.1f}",
            f"{math.degrees(width):.1f}",
            "OK" if width >= MIN_RANGE_RAD else "",
        )
    return table
