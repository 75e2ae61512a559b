"""Fixtures for the bridge tests: a leak check on every test, and a rig of virtual motors + bridge + frame log, for each family."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import re
import threading
import time
from importlib import resources

import can
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.damiao import frames as dm
from firmware_bridge.damiao.virtual import VirtualFirmware
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.server import VirtualMotorServer
from firmware_bridge.robstride import frames as rs
from firmware_bridge.robstride.virtual import JointPhysics, VirtualMotorSpec, VirtualRobstride

_channels = itertools.count()


@pytest.fixture(autouse=True)
def no_leaks(no_can_leaks):
    """Every test here must close its buses and threads (fixture in tests/conftest.py)."""
    yield


def _robstride_text(text: str) -> str:
    """The shipped Damiao table's joints, limits and ids as RobStride O3s (no master ids; motor-side protections)."""
    text = re.sub(r"(?m)^master_id = .*\n", "", text)
    limits = 'family = "robstride"\nmodel = "O3"\nlimit_spd = 20.0\nlimit_cur = 20.0\nlimit_torque = 17.0'
    return re.sub(r'(?m)^model = "DM\w+"$', limits, text)


def fast_table(family: str = "damiao", **bridge) -> MotorTable:
    """A shipped-like 14-motor table of ``family`` with short ramps and generous timeouts, so tests stay quick on a busy CPU."""
    if family == "damiao":
        table = MotorTable.default()
    else:
        text = resources.files("firmware_bridge").joinpath("motors.toml").read_text()
        table = MotorTable.from_toml(_robstride_text(text), source="motors.toml (as RobStride O3s)")
    settings = {"enable_ramp_s": 0.05, "damping_s": 0.05, "park_timeout_s": 5.0, "max_feedback_age_ms": 2000.0, **bridge}
    return dataclasses.replace(table, motor_timeout_ms=1000.0, bridge=dataclasses.replace(table.bridge, **settings))


@dataclasses.dataclass(frozen=True)
class Sent:
    """One host frame to a motor, decoded by its family: kind MIT, ENABLE, DISABLE, CLEAR or OTHER (parameters, state requests)."""

    joint: str
    kind: str
    command: object = None  # the family's MitCommand (motor units), MIT frames only


class Family:
    """What the bus tests need to know of one motor family: its table, its virtual motors, its frames and their quanta."""

    name: str

    def table(self, **bridge) -> MotorTable:
        return fast_table(self.name, **bridge)

    def server(self, table, channel, *, positions, physics, seed, rx_queue_frames) -> VirtualMotorServer: ...

    def decode(self, table: MotorTable, msg: can.Message) -> Sent | None:
        """What the host sent to which motor, or None for a motor's reply (or another family's frame)."""

    def is_reply(self, msg: can.Message, table: MotorTable) -> bool: ...

    def quantum(self, m, field: str) -> float:
        """One encoding step of a field of the MIT frame, in motor units: q, v, kp, kd, t."""

    def joint_positions(self, fw: VirtualMotorServer, table: MotorTable) -> dict[str, float]:
        return fw.positions()

    def faults(self) -> list:
        """Four faults of the family, to inject (their ``.name`` is what a trip names)."""


class Damiao(Family):
    name = "damiao"

    def server(self, table, channel, *, positions, physics, seed, rx_queue_frames):
        return VirtualFirmware(table, channel, positions=positions, physics=physics, seed=seed, rx_queue_frames=rx_queue_frames)

    def decode(self, table, msg):
        if msg.is_extended_id:
            return None
        m = next((m for m in table.motors if m.motor_id == msg.arbitration_id), None)
        if m is None:
            return None if msg.arbitration_id != dm.REGISTER_ID else Sent("?", "OTHER")
        cmd = dm.decode_system(msg.data)
        if cmd is None:
            return Sent(m.joint, "MIT", dm.decode_mit(msg.data, m.ranges))
        names = {dm.SystemCommand.ENABLE: "ENABLE", dm.SystemCommand.DISABLE: "DISABLE", dm.SystemCommand.CLEAR_ERROR: "CLEAR"}
        return Sent(m.joint, names.get(cmd, "OTHER"))

    def is_reply(self, msg, table):
        return msg.arbitration_id in {m.master_id for m in table.motors}

    def quantum(self, m, field):
        r = m.ranges
        spans = {"q": (-r.pmax, r.pmax, 16), "v": (-r.vmax, r.vmax, 12), "kp": (0, dm.KP_MAX, 12), "kd": (0, dm.KD_MAX, 12)}
        return dm.step(*spans.get(field, (-r.tmax, r.tmax, 12)))

    def faults(self):
        return [dm.MotorState.ROTOR_OVERHEAT, dm.MotorState.MOS_OVERHEAT, dm.MotorState.OVERCURRENT, dm.MotorState.COMMUNICATION_LOST]


class Robstride(Family):
    name = "robstride"

    def server(self, table, channel, *, positions, physics, seed, rx_queue_frames):
        if positions is None:
            positions = [m.rest for m in table.motors]
        elif isinstance(positions, dict):
            positions = [positions[j] for j in table.joints]
        physics = physics or {}
        specs = [
            VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(q), physics=physics.get(m.joint, JointPhysics()))
            for m, q in zip(table.motors, positions, strict=True)
        ]
        return VirtualRobstride(specs, channel, seed=seed, rx_queue_frames=rx_queue_frames)

    def decode(self, table, msg):
        if not msg.is_extended_id:
            return None
        parts = rs.split_id(msg.arbitration_id)
        m = next((m for m in table.motors if m.motor_id == parts.target), None)
        if parts.comm_type == rs.CommType.MIT_CONTROL:
            return Sent(m.joint, "MIT", rs.decode_mit(msg.arbitration_id, msg.data, m.ranges).command)
        if self.is_reply(msg, table) or m is None:
            return None
        if parts.comm_type == rs.CommType.ENABLE:
            return Sent(m.joint, "ENABLE")
        if parts.comm_type == rs.CommType.STOP:
            return Sent(m.joint, "CLEAR" if rs.decode_stop(msg.arbitration_id, msg.data).clear_faults else "DISABLE")
        return Sent(m.joint, "OTHER")

    def is_reply(self, msg, table):
        parts = rs.split_id(msg.arbitration_id)
        return parts.comm_type != rs.CommType.MIT_CONTROL and parts.target in (rs.HOST_ID, rs.GET_ID_REPLY_TARGET)

    def quantum(self, m, field):
        r = m.ranges
        spans = {"q": (-r.pmax, r.pmax), "v": (-r.vmax, r.vmax), "kp": (0, r.kpmax), "kd": (0, r.kdmax)}
        return rs.step(*spans.get(field, (-r.tmax, r.tmax)))

    def joint_positions(self, fw, table):
        return {j: table.motor(j).to_joint(p) for j, p in fw.positions().items()}  # RobStride reports motor rad

    def faults(self):
        return [
            rs.FeedbackFault.OVER_TEMPERATURE,
            rs.FeedbackFault.UNDERVOLTAGE,
            rs.FeedbackFault.OVERCURRENT,
            rs.FeedbackFault.STALL_OVERLOAD,
        ]


FAMILIES = {f.name: f for f in (Damiao(), Robstride())}


@pytest.fixture(params=list(FAMILIES))
def family(request) -> Family:
    """Each bus test runs for every motor family; a family-specific test names it (``test_damiao_...``) and
    parametrizes this fixture with that family alone."""
    return FAMILIES[request.param]


class FrameLog(can.Listener):
    """Every frame seen on a channel, from a third virtual bus (like candump), decoded by the family."""

    def __init__(self, channel: str, table: MotorTable, family: Family):
        self.table, self.family = table, family
        self.frames: list[can.Message] = []
        self._lock = threading.Lock()
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._notifier = can.Notifier(self._bus, [self], timeout=0.05)
        self.bus: MotorBus | None = None  # whose sent frames settle() waits for

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append(msg)

    def snapshot(self) -> list[can.Message]:
        with self._lock:
            return list(self.frames)

    def settle(self, host_frames: int, timeout: float = 5.0) -> list[can.Message]:
        """Wait until the log holds the ``host_frames`` frames the host sent (it is filled by a thread)."""
        deadline = time.monotonic() + timeout
        while True:
            frames = self.snapshot()
            sent = sum(1 for f in frames if not f.is_error_frame and not self.family.is_reply(f, self.table))
            if sent >= host_frames or time.monotonic() > deadline:
                return frames
            time.sleep(0.01)

    def frames_now(self) -> list[can.Message]:
        """Every frame so far, once the log has caught up with what the bridge sent."""
        return self.settle(self.bus.frames_sent) if self.bus is not None else self.snapshot()

    def sent(self, since: float = -math.inf) -> list[tuple[Sent, float]]:
        """(host frame decoded, its timestamp) for every frame the host sent to a motor."""
        out = []
        for msg in self.frames_now():
            if msg.is_error_frame or msg.timestamp < since:
                continue
            s = self.family.decode(self.table, msg)
            if s is not None and s.joint != "?":
                out.append((s, msg.timestamp))
        return out

    def close(self) -> None:
        self._notifier.stop()
        self._bus.shutdown()

    def mit_frames(self) -> list[tuple[str, object]]:
        """(joint, MitCommand in motor units) for every MIT command frame, in bus order."""
        return [(s.joint, s.command) for s, _ in self.sent() if s.kind == "MIT"]

    def commands(self) -> list[tuple[str, str]]:
        """(joint, MIT | ENABLE | DISABLE | CLEAR | OTHER) for every frame the host sent to a motor."""
        return [(s.joint, s.kind) for s, _ in self.sent()]


@dataclasses.dataclass
class Rig:
    firmware: VirtualMotorServer
    bus: MotorBus
    log: FrameLog
    table: MotorTable
    channel: str
    family: Family

    def positions(self) -> dict[str, float]:
        """The virtual motors' joint positions now."""
        return self.family.joint_positions(self.firmware, self.table)

    def all_disabled(self) -> bool:
        """No motor enabled and none in a fault."""
        return all(not s.enabled and not s.is_fault for s in self.firmware.statuses().values())


@pytest.fixture
def rig(family):
    """A factory: ``with rig(...) as r`` gives a running virtual motor server of the family, a frame log and an unopened MotorBus."""

    @contextlib.contextmanager
    def make(table: MotorTable | None = None, *, positions=None, physics=None, seed=0, rx_queue_frames=64, **bus_options):
        table = table or family.table()
        channel = f"bridge-test-{next(_channels)}"
        options = {"interface": "virtual", "period_s": 0.01, "reply_timeout_s": 0.25, **bus_options}
        firmware = family.server(table, channel, positions=positions, physics=physics, seed=seed, rx_queue_frames=rx_queue_frames)
        firmware.start()
        log = FrameLog(channel, table, family)
        bus = MotorBus(table, channel, **options)
        log.bus = bus
        try:
            yield Rig(firmware, bus, log, table, channel, family)
        finally:
            try:
                bus.close()
            finally:
                log.close()
                firmware.stop()
        assert firmware.errors == [], f"the virtual firmware broke on frames: {firmware.errors}"

    return make


@pytest.fixture
def table_with(family):
    """``table_with(**bridge_settings)``: the family's fast test table with some [bridge] settings changed."""
    return family.table
