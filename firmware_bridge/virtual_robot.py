"""A virtual robot for any motor table: the virtual motors of every family it names, and the table re-pointed at them.

::

    robot = VirtualRobot(table, "kinrt-virtual-robot-0").start()
    bus = MotorBus(robot.table, robot.channel, interface="virtual")   # the real devices are never opened
    ...
    robot.stop()

- Damiao motors are served by one ``VirtualFirmware``, RobStride motors by one ``VirtualRobstride``
  per channel, so a mixed table (the DIYRobot's RobStride arms with its Damiao base and lift) works.
- A channel whose interface is ``robstride_at`` keeps it: its device becomes one end of a
  ``SerialCable`` and the channel's ``VirtualRobstride`` serves a ``RobStrideATBus`` opened on the
  other end, so every frame crosses the pseudo-terminals as the adapter's AT bytes, both ways.
  Closing that cable (``cables[name].close()``) unplugs the adapter.
- Every other channel becomes an in-process python-can ``virtual`` bus whose name is unique to
  this robot (``CHANNEL-NAME``; motors without a channel are on ``CHANNEL`` itself).

Faults are injected through the family's own simulator (``damiao``, ``robstride[channel]``) or,
by joint, with ``inject_fault`` and ``silence``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from firmware_bridge.errors import MotorTableError
from firmware_bridge.motor_table import ChannelSpec, MotorTable
from firmware_bridge.protocol import MotorState
from firmware_bridge.robstride import FeedbackFault, MotorMode
from firmware_bridge.robstride_at import RobStrideATBus
from firmware_bridge.serial_cable import SerialCable
from firmware_bridge.virtual_firmware import VirtualFirmware, VirtualMotor
from firmware_bridge.virtual_robstride import VirtualMotorSpec, VirtualRobstride, VirtualRobstrideMotor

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
        self.damiao: VirtualFirmware | None = None
        self.robstride: dict[str | None, VirtualRobstride] = {}  # by table channel (None: the robot channel)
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
            damiao = [dataclasses.replace(m, channel=self._devices[m.channel]) for m in table.motors if m.family == "damiao"]
            if damiao:  # VirtualFirmware serves each motor on the virtual bus its channel names
                positions = {m.joint: m.to_joint(self._positions[m.joint]) if m.joint in self._positions else m.rest for m in damiao}
                damiao_table = dataclasses.replace(table, motors=tuple(damiao), channels=())
                self.damiao = VirtualFirmware(damiao_table, self.channel, positions=positions).start()
            groups: dict[str | None, list[VirtualMotorSpec]] = {}
            for m in table.motors:
                if m.family == "robstride":
                    position = self._positions.get(m.joint, m.to_motor(m.rest))
                    groups.setdefault(m.channel, []).append(VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=position))
            for name, specs in groups.items():
                if name in self.at_buses:
                    arm = VirtualRobstride(specs, bus=self.at_buses[name])
                else:
                    arm = VirtualRobstride(specs, self._devices[name])
                self.robstride[name] = arm.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop every simulator, close the motor-side buses, unplug the cables; safe to call twice."""
        for arm in self.robstride.values():
            arm.stop()
        for bus in self.at_buses.values():
            bus.shutdown()
        for cable in self.cables.values():
            cable.close()
        if self.damiao is not None:
            self.damiao.stop()

    def __enter__(self) -> VirtualRobot:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- inspection ---------------------------------------------------------------------------------------

    def motor(self, joint: str) -> VirtualMotor | VirtualRobstrideMotor:
        """A simulated motor by joint name (a Damiao ``VirtualMotor`` or a ``VirtualRobstrideMotor``)."""
        if self._family.get(joint) == "damiao" and self.damiao is not None:
            return self.damiao.motor(joint)
        return self._arm_of(joint).motor(joint)

    def states(self) -> dict[str, MotorState]:
        """The Damiao motors' states by joint."""
        return self.damiao.states() if self.damiao is not None else {}

    def modes(self) -> dict[str, MotorMode]:
        """The RobStride motors' modes by joint."""
        return {joint: mode for arm in self.robstride.values() for joint, mode in arm.modes().items()}

    def disabled(self) -> bool:
        """True when no simulated motor is enabled (Damiao disabled or faulted, RobStride in reset mode)."""
        return all(s is not MotorState.ENABLED for s in self.states().values()) and set(self.modes().values()) <= {MotorMode.RESET}

    @property
    def errors(self) -> list[str]:
        """Simulator bugs met while serving, from every family (tests assert this stays empty)."""
        arms = [e for arm in self.robstride.values() for e in arm.errors]
        return (self.damiao.errors if self.damiao is not None else []) + arms

    # --- fault injection ----------------------------------------------------------------------------------

    def inject_fault(self, joint: str, fault: MotorState | FeedbackFault) -> None:
        """Latch a fault on one motor: a Damiao ``MotorState`` fault nibble, or RobStride ``FeedbackFault`` bits."""
        if self._family.get(joint) == "damiao":
            self.damiao.inject_fault(joint, fault)
        else:
            self._arm_of(joint).inject_fault(joint, FeedbackFault(fault))

    def silence(self, joint: str) -> None:
        """The motor stops answering (unpowered, miswired)."""
        if self._family.get(joint) == "damiao":
            self.damiao.silence(joint)
        else:
            self._arm_of(joint).silence(joint)

    def _arm_of(self, joint: str) -> VirtualRobstride:
        for arm in self.robstride.values():
            if joint in arm.motors:
                return arm
        raise KeyError(f"no virtual motor drives {joint!r}")
