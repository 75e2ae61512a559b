"""The one virtual-motor server: simulated motors of any family answering on python-can buses, with fault injection.

A family's simulated motor (``damiao.virtual``, ``robstride.virtual``) is a ``VirtualMotor``: it
says which frames are addressed to it, answers them (``handle``), may send frames unasked
(``due``), integrates its physics lazily up to a time (``advance``) and reports its ``status``.
``VirtualMotorServer`` does the rest alike for every family: one serving thread per channel (a
``can.Bus(interface="virtual")`` it opens, or a bus it is given, such as the AT adapter on a pty
cable), the timing (it wakes for the next delayed frame or unasked report, else every 10 ms), and
the fault-injection API, every motor keyed by its name (the joint) or its CAN id:
``drop_replies``, ``delay_replies``, ``silence``, ``inject_fault``, ``stick``, ``bus_off``, ``jam``.
"""

from __future__ import annotations

import heapq
import itertools
import random
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TypeVar

import can

from firmware_bridge.errors import ProtocolError
from firmware_bridge.frame import Frame
from firmware_bridge.motor_protocol import Status
from firmware_bridge.watchdog import CAN_ERR_BUSOFF

RX_QUEUE_FRAMES = 64  # the motor side's receive buffer; a jammed firmware fills it and host sends fail
MAX_WAIT_S = 0.01  # the serving thread's longest block in recv, so stop() is prompt

Keys = Iterable[str | int] | str | int | None
T = TypeVar("T")


class VirtualMotor(ABC):
    """One simulated motor's firmware, as the server drives it; its family fills in the frames and the physics."""

    extended_ids: bool  # 29-bit CAN ids

    def __init__(self, key: str, motor_id: int):
        self.key, self.motor_id = key, motor_id
        # Fault injection, set through the server
        self.silent = False  # answers nothing, sends nothing
        self.stuck = False  # the shaft is jammed where it is
        self.drop = self.delay = self.delay_s = 0.0  # fraction of frames lost; fraction held back by delay_s

    @abstractmethod
    def addressed(self, arbitration_id: int, data: bytes) -> bool:
        """Whether a host frame (of this family's id width) is for this motor."""

    @abstractmethod
    def handle(self, arbitration_id: int, data: bytes, now: float) -> list[Frame]:
        """Apply one frame addressed to this motor; return what it answers. Raises ProtocolError on a bad frame."""

    @abstractmethod
    def advance(self, now: float) -> None:
        """Integrate the physics up to ``now``."""

    @abstractmethod
    def inject_fault(self, *args, **kwargs) -> None:
        """Latch a fault, in the family's own terms (the motor has been advanced to now)."""

    @property
    @abstractmethod
    def status(self) -> Status:
        """What the motor's next reply would say of itself: enabled, mode, faults by name."""

    @property
    @abstractmethod
    def position(self) -> float:
        """Where the motor reports its shaft (the family says in which units)."""

    def due(self, now: float) -> list[Frame]:
        """Frames the motor sends unasked by ``now`` (fault reports, active reports)."""
        return []

    def next_due(self) -> float | None:
        """When the motor next sends unasked (``time.monotonic()``), or None."""
        return None

    def on_silence(self, silent: bool) -> None:
        """A family's own reaction to being silenced (stop its reports); none by default."""
        return None


class VirtualMotorServer:
    """Virtual motors by channel, each channel served from a thread of its own."""

    def __init__(
        self,
        channels: Mapping[str, Sequence[VirtualMotor]],
        *,
        buses: Mapping[str, can.BusABC] | None = None,
        seed: int = 0,
        rx_queue_frames: int = RX_QUEUE_FRAMES,
        name: str = "virtual-motors",
    ):
        """``channels``: the motors on each channel; ``buses``: a channel's bus when it is given (its owner closes it),
        else the server opens and closes a python-can ``virtual`` bus of that name."""
        self._channels = {ch: list(motors) for ch, motors in channels.items()}
        self.motors: dict[str, VirtualMotor] = {}
        for motor in (m for motors in self._channels.values() for m in motors):
            if motor.key in self.motors:
                raise ValueError(f"two virtual motors are named {motor.key!r}")
            self.motors[motor.key] = motor
        self._by_id = {m.motor_id: m for m in self.motors.values()}
        self._given = dict(buses or {})
        self._name = name
        self._rx_queue_frames = rx_queue_frames
        self._lock = threading.RLock()
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._jammed = threading.Event()
        self._bus_off: set[str] = set()
        self._buses: dict[str, can.BusABC] = {}
        self._threads: list[threading.Thread] = []
        self.frames_received = 0
        self.errors: list[str] = []  # simulator bugs met while serving (a frame that broke it, not a bad frame)

    # --- lifecycle ----------------------------------------------------------------------------------------

    def start(self):
        if self._threads:
            return self
        self._stop.clear()
        try:
            for channel, motors in self._channels.items():
                bus = self._given.get(channel) or can.Bus(interface="virtual", channel=channel, rx_queue_size=self._rx_queue_frames)
                self._buses[channel] = bus
                thread = threading.Thread(target=self._serve, args=(channel, bus, motors), name=f"{self._name}-{channel}", daemon=True)
                self._threads.append(thread)
                thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop serving; shut down only the buses this server opened (a given bus stays its owner's). Safe to call twice."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5)
        for channel, bus in self._buses.items():
            if channel not in self._given:
                bus.shutdown()
        self._threads.clear()
        self._buses.clear()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- inspection ---------------------------------------------------------------------------------------

    def motor(self, key: str | int) -> VirtualMotor:
        """A motor by name or by CAN id."""
        return self._by_id[key] if isinstance(key, int) else self.motors[key]

    def _present(self) -> None:
        now = time.monotonic()
        for motor in self.motors.values():
            motor.advance(now)

    def positions(self) -> dict[str, float]:
        """Every motor's reported position now (its family's units), stepped to the present."""
        with self._lock:
            self._present()
            return {key: m.position for key, m in self.motors.items()}

    def statuses(self) -> dict[str, Status]:
        """Every motor's status now: enabled, mode, faults by name."""
        with self._lock:
            self._present()
            return {key: m.status for key, m in self.motors.items()}

    def act(self, key: str | int, action: Callable[[VirtualMotor, float], T]) -> T:
        """``action(motor, now)`` under the serving lock, the motor stepped to now: a family's own injection or probe."""
        with self._lock:
            m, now = self.motor(key), time.monotonic()
            m.advance(now)
            return action(m, now)

    # --- fault injection ----------------------------------------------------------------------------------

    def _targets(self, keys: Keys) -> list[VirtualMotor]:
        if keys is None:
            return list(self.motors.values())
        if isinstance(keys, str | int):
            keys = [keys]
        return [self.motor(k) for k in keys]

    def drop_replies(self, fraction: float, keys: Keys = None) -> None:
        """Lose this fraction of every frame the motors send (replies and reports)."""
        with self._lock:
            for m in self._targets(keys):
                m.drop = fraction

    def delay_replies(self, fraction: float, delay_s: float, keys: Keys = None) -> None:
        """Hold this fraction of the motors' frames back by ``delay_s`` seconds."""
        with self._lock:
            for m in self._targets(keys):
                m.delay, m.delay_s = fraction, delay_s

    def silence(self, key: str | int, silent: bool = True) -> None:
        """The motor ignores everything and sends nothing (unpowered, miswired, wrong id)."""
        with self._lock:
            m = self.motor(key)
            m.silent = silent
            m.on_silence(silent)

    def inject_fault(self, key: str | int, *args, **kwargs) -> None:
        """Latch a fault on one motor, in its family's terms (see the family's ``inject_fault``)."""
        self.act(key, lambda m, now: m.inject_fault(*args, **kwargs))

    def stick(self, key: str | int) -> None:
        """The joint jams where it is (a collision or a stripped gear); the motor keeps pushing."""
        self.act(key, lambda m, now: setattr(m, "stuck", True))

    def bus_off(self, channel: str | None = None) -> None:
        """The controller goes bus-off: one error frame with CAN_ERR_BUSOFF, then silence on that channel."""
        channel = channel or next(iter(self._channels))
        with self._lock:
            self._bus_off.add(channel)
        self._buses[channel].send(
            can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))
        )

    def jam(self) -> None:
        """Stop draining the receive buffers: once they are full the host's sends fail (ENOBUFS)."""
        self._jammed.set()

    # --- serving ------------------------------------------------------------------------------------------

    def _next_wake(self, delayed: list, motors: list[VirtualMotor]) -> float:
        """Seconds the serving thread may block in recv: until the next delayed frame or report, at most MAX_WAIT_S."""
        now = time.monotonic()
        due = [delayed[0][0]] if delayed else []
        with self._lock:
            due += [t for m in motors if not m.silent and (t := m.next_due()) is not None]
        return max(0.0, min([MAX_WAIT_S, *(t - now for t in due)]))

    def _serve(self, channel: str, bus: can.BusABC, motors: list[VirtualMotor]) -> None:
        delayed: list[tuple[float, int, bool, Frame]] = []
        order = itertools.count()
        while not self._stop.is_set():
            if self._jammed.is_set():
                self._stop.wait(0.005)
                continue
            try:
                msg = bus.recv(timeout=self._next_wake(delayed, motors))
            except can.CanError:
                msg = None  # a transport hiccup (or a cable unplugged); keep serving,
                self._stop.wait(0.005)  # but never spin on a dead link
            now = time.monotonic()
            sends: list[tuple[bool, Frame]] = []
            with self._lock:
                outgoing: list[tuple[VirtualMotor, Frame]] = []
                if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                    self.frames_received += 1
                    if channel not in self._bus_off:
                        outgoing += self._handle(motors, msg, now)
                if channel not in self._bus_off:
                    for motor in motors:
                        if not motor.silent:
                            outgoing += [(motor, f) for f in motor.due(now)]
                for motor, frame in outgoing:
                    if self._rng.random() < motor.drop:
                        continue
                    if self._rng.random() < motor.delay:
                        heapq.heappush(delayed, (now + motor.delay_s, next(order), motor.extended_ids, frame))
                    else:
                        sends.append((motor.extended_ids, frame))
            while delayed and delayed[0][0] <= now:
                sends.append(heapq.heappop(delayed)[2:])
            for extended, frame in sends:
                self._send(bus, extended, frame)

    def _handle(self, motors: list[VirtualMotor], msg: can.Message, now: float) -> list[tuple[VirtualMotor, Frame]]:
        data = bytes(msg.data)
        motor = next((m for m in motors if m.extended_ids == msg.is_extended_id and m.addressed(msg.arbitration_id, data)), None)
        if motor is None or motor.silent:
            return []
        try:
            return [(motor, f) for f in motor.handle(msg.arbitration_id, data, now)]
        except ProtocolError:
            return []  # a real motor ignores a frame it cannot parse
        except Exception as err:  # noqa: BLE001 - keep serving; tests assert this list stays empty
            self.errors.append(f"{motor.key}: {type(err).__name__}: {err}")
            return []

    @staticmethod
    def _send(bus: can.BusABC, extended: bool, frame: Frame) -> None:
        try:
            bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=extended), timeout=0.05)
        except can.CanError:
            pass  # the host's side went away; nothing on the motor side to do about it
