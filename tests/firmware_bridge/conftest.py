"""Fixtures for the bridge tests: a leak check on every test, and a rig of firmware + bridge + frame log."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import threading
import time

import can
import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.protocol import decode_mit, decode_system
from firmware_bridge.virtual_firmware import VirtualFirmware

_channels = itertools.count()


@pytest.fixture(autouse=True)
def no_leaks(no_can_leaks):
    """Every test here must close its buses and threads (fixture in tests/conftest.py)."""
    yield


def fast_table(**bridge) -> MotorTable:
    """The shipped table with short ramps and generous timeouts, so tests stay quick and robust on a busy CPU."""
    table = MotorTable.default()
    settings = {"enable_ramp_s": 0.05, "damping_s": 0.05, "park_timeout_s": 5.0, "max_feedback_age_ms": 2000.0, **bridge}
    return dataclasses.replace(table, motor_timeout_ms=1000.0, bridge=dataclasses.replace(table.bridge, **settings))


class FrameLog(can.Listener):
    """Every frame seen on a channel, from a third virtual bus (like candump)."""

    def __init__(self, channel: str, table: MotorTable):
        self._replies = {m.master_id for m in table.motors}  # ids only motors send on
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
            sent = sum(1 for f in frames if not f.is_error_frame and f.arbitration_id not in self._replies)
            if sent >= host_frames or time.monotonic() > deadline:
                return frames
            time.sleep(0.01)

    def frames_now(self) -> list[can.Message]:
        """Every frame so far, once the log has caught up with what the bridge sent."""
        return self.settle(self.bus.frames_sent) if self.bus is not None else self.snapshot()

    def close(self) -> None:
        self._notifier.stop()
        self._bus.shutdown()

    def mit_frames(self, table: MotorTable) -> list[tuple[str, object]]:
        """(joint, MitCommand) for every MIT command frame, in bus order."""
        by_id = {m.motor_id: m for m in table.motors}
        out = []
        for msg in self.frames_now():
            m = by_id.get(msg.arbitration_id)
            if m is not None and decode_system(msg.data) is None:
                out.append((m.joint, decode_mit(msg.data, m.ranges)))
        return out

    def commands(self, table: MotorTable) -> list[tuple[str, str]]:
        """(joint, 'MIT' | system command name) for every frame the host sent to a motor id."""
        by_id = {m.motor_id: m for m in table.motors}
        out = []
        for msg in self.frames_now():
            m = by_id.get(msg.arbitration_id)
            if m is not None:
                cmd = decode_system(msg.data)
                out.append((m.joint, "MIT" if cmd is None else cmd.name))
        return out


@dataclasses.dataclass
class Rig:
    firmware: VirtualFirmware
    bus: MotorBus
    log: FrameLog
    table: MotorTable
    channel: str


@pytest.fixture
def rig():
    """A factory: ``with rig(...) as r`` gives a running virtual firmware, a frame log and an unopened MotorBus."""

    @contextlib.contextmanager
    def make(table: MotorTable | None = None, *, positions=None, physics=None, seed=0, rx_queue_frames=64, **bus_options):
        table = table or fast_table()
        channel = f"bridge-test-{next(_channels)}"
        options = {"interface": "virtual", "period_s": 0.01, "reply_timeout_s": 0.25, **bus_options}
        firmware = VirtualFirmware(table, channel, positions=positions, physics=physics, seed=seed, rx_queue_frames=rx_queue_frames).start()
        log = FrameLog(channel, table)
        bus = MotorBus(table, channel, **options)
        log.bus = bus
        try:
            yield Rig(firmware, bus, log, table, channel)
        finally:
            try:
                bus.close()
            finally:
                log.close()
                firmware.stop()
        assert firmware.errors == [], f"the virtual firmware broke on frames: {firmware.errors}"

    return make


@pytest.fixture
def table_with():
    """``table_with(**bridge_settings)``: the fast test table with some [bridge] settings changed."""
    return fast_table
