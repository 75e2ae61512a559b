"""A virtual robot for any motor table: the virtual motors of every family it names, and the table re-pointed at them.

::

    robot = VirtualRobot(table, "kinrt-virtual-robot-0").start()
    bus = MotorBus(robot.table, robot.channel, interface="virtual")   # the real devices are never opened
    ...
    robot.stop()

- Every motor is its family's virtual motor (``families.virtual_motor_for``), all served by one
  ``VirtualMotorServer``, so a mixed table (the DIYRobot's RobStride arms with its Damiao base and
  lift) works and a new family needs nothing here.
- A channel whose interface is ``robstride_at`` keeps it: its device becomes one end of a
  ``SerialCable`` and the server serves that channel on a ``RobStrideATBus`` opened on the
  other end, so every frame crosses the pseudo-terminals as the adapter's AT bytes, both ways.
  Closing that cable (``cables[name].close()``) unplugs the adapter.
- Every other channel becomes an in-process python-can ``virtual`` bus whose name is unique to
  this robot (``CHANNEL-NAME``; motors without a channel are on ``CHANNEL`` itself).

Faults are injected by joint through ``server`` (the shared API: ``drop_replies``, ``silence``,
``inject_fault`` in the family's terms...), or with ``inject_fault`` and ``silence`` here.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping

from firmware_bridge.damiao.frames import MotorState
from firmware_bridge.errors import MotorTableError
from firmware_bridge.families import virtual_motor_for
from firmware_bridge.motor_protocol import Status
from firmware_bridge.motor_table import ChannelSpec, MotorTable
from firmware_bridge.rehearsal.serial_cable import SerialCable
from firmware_bridge.rehearsal.server import VirtualMotor, VirtualMotorServer
from firmware_bridge.robstride.at_adapter import RobStrideATBus
from firmware_bridge.robstride.frames import FeedbackFault, MotorMode

AT_INTERFACE = "robstride_at"


VIRTUAL_WRITE_TIMEOUT_S = 1.0  # see VirtualRobot.start


class VirtualRobot:
    """Every motor of ``table`` simulated in-process; ``table`` (after ``start``) points the bus at them."""

    def __init__(self, table: MotorTable, channel: str, *, motor_positions: Mapping[str, float] | None = None):
        """``channel``: the robot channel's unique virtual bus name, and the prefix of every other one.
        ``motor_positions``: power-on motor positions (motor rad) by joint; by default each motor at its rest pose."""
        self.channel = channel
        self.source = table
        self.table: MotorTable | None = None  # the re-pointed table, once started
        self._positions = dict(motor_positions or {})
        self._devices: dict[str | None, str] = {None: channel, **{n: f"{channel}-{n}" for n in table.channel_names}}
        self._at = {n for n in table.channel_names if table.channel(n).interface == AT_INTERFACE}
        for m in table.motors:
            if m.channel in self._at and m.family != "robstride":
                # The AT adapter carries only 29-bit frames; a Damiao motor (11-bit ids) cannot be reached through it.
                raise MotorTableError(f"{table.source}: {m.label()}: a {m.family} motor cannot be on {AT_INTERFACE} channel {m.channel!r}")
        self.server: VirtualMotorServer | None = None  # every motor of the table, once started
        self.cables: dict[str, SerialCable] = {}  # by table channel, the robstride_at ones
        self.at_buses: dict[str, RobStrideATBus] = {}  # the motor-side end of each cable
        self._family = {m.joint: m.family for m in table.motors}

    # --- lifecycle ----------------------------------------------------------------------------------------

    def start(self) -> VirtualRobot:
        table = self.source
        try:
            channels = []
            for name in table.channel_names:
                if name in self._at:
                    cable = self.cables[name] = SerialCable(name=f"serial-cable-{self._devices[name]}")
                    host, adapter = cable.paths
                    # The motor side needs no pacing and nothing to drain: the cable was made just now. Both ends share
                    # this process's CPU and GIL with the policy, so a write may wait for the interpreter longer than
                    # a real adapter ever makes it wait: a second, not 0.1 s, before a write counts as stuck.
                    self.at_buses[name] = RobStrideATBus(
                        adapter, drain_quiet_s=0.0, frame_gap_s=0.0, write_timeout_s=VIRTUAL_WRITE_TIMEOUT_S
                    )
                    channels.append(ChannelSpec(name, AT_INTERFACE, host, options=(("write_timeout_s", VIRTUAL_WRITE_TIMEOUT_S),)))
                else:
                    channels.append(ChannelSpec(name, "virtual", self._devices[name]))
            self.table = dataclasses.replace(table, channels=tuple(channels))
            now = time.monotonic()
            served: dict[str, list[VirtualMotor]] = {}
            for m in table.motors:
                position = self._positions.get(m.joint, m.to_motor(m.rest))
                served.setdefault(self._devices[m.channel], []).append(virtual_motor_for(m.family)(m, position, now))
            buses = {self._devices[name]: bus for name, bus in self.at_buses.items()}
            self.server = VirtualMotorServer(served, buses=buses, name="virtual-robot").start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop every simulator, close the motor-side buses, unplug the cables; safe to call twice."""
        if self.server is not None:
            self.server.stop()
        for bus in self.at_buses.values():
            bus.shutdown()
        for cable in self.cables.values():
            cable.close()

    def __enter__(self) -> VirtualRobot:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- inspection ---------------------------------------------------------------------------------------

    def motor(self, joint: str) -> VirtualMotor:
        """A simulated motor by joint name (a Damiao ``VirtualDamiaoMotor`` or a ``VirtualRobstrideMotor``)."""
        return self.server.motor(joint)

    def positions(self) -> dict[str, float]:
        """Every motor's reported position now, in its family's units (Damiao: joint units; RobStride: motor rad)."""
        return self.server.positions()

    def statuses(self) -> dict[str, Status]:
        return self.server.statuses()

    def states(self) -> dict[str, MotorState]:
        """The Damiao motors' states by joint."""
        return {j: MotorState(s.code) for j, s in self.statuses().items() if self._family[j] == "damiao"}

    def modes(self) -> dict[str, MotorMode]:
        """The RobStride motors' modes by joint."""
        return {j: MotorMode[s.mode] for j, s in self.statuses().items() if self._family[j] == "robstride"}

    def disabled(self) -> bool:
        """True when no simulated motor is enabled (Damiao disabled or faulted, RobStride in reset mode)."""
        return not any(s.enabled for s in self.statuses().values())

    def back_drive(self, joint: str, position: float) -> bool:
        """A hand moves a disabled RobStride motor to ``position`` (reported motor rad); False while it is enabled."""
        return self.server.act(joint, lambda m, now: m.back_drive(position, now))

    @property
    def errors(self) -> list[str]:
        """Simulator bugs met while serving, from every family (tests assert this stays empty)."""
        return list(self.server.errors) if self.server is not None else []

    # --- fault injection ----------------------------------------------------------------------------------

    def inject_fault(self, joint: str, fault: MotorState | FeedbackFault) -> None:
        """Latch a fault on one motor: a Damiao ``MotorState`` fault nibble, or RobStride ``FeedbackFault`` bits."""
        self.server.inject_fault(joint, fault)

    def silence(self, joint: str) -> None:
        """The motor stops answering (unpowered, miswired)."""
        self.server.silence(joint)
