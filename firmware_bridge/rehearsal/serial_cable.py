"""A null-modem cable between two pseudo-terminal paths: real serial bytes, no hardware.

::

    cable = SerialCable()                      # two pty pairs, their masters relayed both ways
    host, device = cable.paths                 # open each with pyserial (or the robstride_at bus)
    ...
    cable.bytes_carried                        # (host -> device, device -> host) byte counts
    cable.close()                              # the link dies: both ends read and write EIO

Whatever one end writes, the other end reads, unchanged and in order. This stands in for a
USB-serial adapter and its cable (the RobStride CH340 "AT" adapter) when the other end is a
virtual motor set: the bytes cross the kernel's tty layer exactly as they would on the robot.
Closing the cable is also how a test unplugs the adapter mid-run.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty


class SerialCable:
    """Two pty pairs whose masters are relayed to each other: a serial link between two slave paths."""

    def __init__(self, name: str = "serial-cable") -> None:
        self._pairs = [os.openpty(), os.openpty()]
        for master, slave in self._pairs:
            tty.setraw(slave)  # no echo, no line editing: bytes pass untouched
            os.set_blocking(master, False)  # a full buffer at the far end drops bytes (an overrun), never blocks the relay
        self.paths: tuple[str, str] = tuple(os.ttyname(slave) for _, slave in self._pairs)
        self._carried = [0, 0]
        self.dropped_bytes = 0  # written while the far end's buffer was full (nobody reading)
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._relay, name=name, daemon=True)
        self._thread.start()

    @property
    def bytes_carried(self) -> tuple[int, int]:
        """Bytes relayed so far: (written at paths[0] -> read at paths[1], the other way)."""
        return self._carried[0], self._carried[1]

    @property
    def closed(self) -> bool:
        return self._closed

    def _relay(self) -> None:
        a, b = (master for master, _ in self._pairs)
        other, direction = {a: b, b: a}, {a: 0, b: 1}
        while not self._stop.is_set():
            for fd in select.select([a, b], [], [], 0.01)[0]:
                try:
                    data = os.read(fd, 4096)
                except OSError:  # a side with no opener yet reads EIO (and stays readable): nothing to carry, do not spin
                    time.sleep(0.001)
                    continue
                # Counted before the write: once the far end can read a byte, the count already holds it.
                self._carried[direction[fd]] += len(data)
                try:
                    written = os.write(other[fd], data)
                except BlockingIOError:
                    written = 0
                self._carried[direction[fd]] -= len(data) - written
                self.dropped_bytes += len(data) - written

    def close(self) -> None:
        """Stop relaying and close every end: whoever still has a path open sees the line hang up."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=5)
        for master, slave in self._pairs:
            os.close(master)
            os.close(slave)

    def __enter__(self) -> SerialCable:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
