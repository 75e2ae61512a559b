"""A python-can bus for RobStride's CH340 serial USB-CAN "AT" adapter (one per DIYRobot arm).

The adapter is a plain serial port (raw 8N1, 921600 baud by default; 115200 to 2M
accepted) that carries CAN frames in a fixed binary layout, both ways::

    "AT" | header: 4 bytes big-endian, (can_id << 3) | 0b100 | length: 1 byte | data | "\\r\\n"

so an 8-byte frame is 17 bytes on the wire. Only the extended-id data-frame layout
(flag bits 0b100) is known, so that is all this bus sends or accepts: standard ids,
remote, error and FD frames are refused with a ``can.CanError`` that names why.
There is no init string; on open the input is drained until the line goes quiet.

Registered as python-can's ``robstride_at`` interface (pyproject entry point), so::

    bus = can.Bus(interface="robstride_at", channel="/dev/diyrobot/follower-left")

The wire format has no checksum: the parser resynchronizes on the next "AT" after
anything that is not a well-formed frame, counts what it skipped and never raises.
Port failures (unplugged, write stuck) raise ``can.CanOperationError`` so the bus
driver's watchdog can put the robot in its safe state.
"""

from __future__ import annotations

import errno
import logging
import select
import threading
import time
from collections import deque
from dataclasses import dataclass

import can
import serial

log = logging.getLogger("firmware_bridge.robstride.at_adapter")

START = b"AT"
END = b"\r\n"
EXTENDED_DATA_FLAGS = 0b100  # the low three header bits of every frame this adapter is known to carry
FLAG_MASK = 0b111
MAX_EXTENDED_ID = (1 << 29) - 1
MAX_DATA_LENGTH = 8
HEADER_LENGTH = len(START) + 4 + 1  # "AT", the id word, the length byte
MIN_FRAME_LENGTH = HEADER_LENGTH + len(END)
MAX_FRAME_LENGTH = MIN_FRAME_LENGTH + MAX_DATA_LENGTH

ADAPTER_BITRATE = 1_000_000  # RobStride's CAN bus rate; no command is known that sets the adapter's rate
MIN_BAUDRATE, MAX_BAUDRATE = 115_200, 2_000_000


def serial_port_hint(port: str, busy: bool = False) -> str:
    """What to check when a serial adapter's port does not open: it is a tty, not a network interface, so no
    ``ip link`` can bring it up."""
    if busy:
        return (
            f"{port} is already open (it is opened exclusively): close the other program using it, and give each channel "
            "of the motor table its own adapter (one adapter serves one arm)"
        )
    return (
        f"check that the adapter is plugged in and {port} is its port (ls -l /dev/serial/by-id/), that you may open it "
        "(the dialout group: sudo usermod -aG dialout $USER, then log in again), and that no other program has it open"
    )


class UnsupportedFrameError(can.CanError):
    """A frame the AT adapter cannot carry (not a link failure: nothing was written)."""


@dataclass(frozen=True)
class ATFrame:
    arbitration_id: int  # 29-bit extended id
    data: bytes  # 0 to 8 bytes


def encode_at_frame(arbitration_id: int, data: bytes) -> bytes:
    """The adapter's bytes for one extended-id data frame."""
    if not 0 <= arbitration_id <= MAX_EXTENDED_ID:
        raise ValueError(f"CAN id 0x{arbitration_id:X} is not a 29-bit extended id")
    data = bytes(data)
    if len(data) > MAX_DATA_LENGTH:
        raise ValueError(f"{len(data)} data bytes: a classic CAN frame carries at most {MAX_DATA_LENGTH}")
    header = (arbitration_id << 3) | EXTENDED_DATA_FLAGS
    return START + header.to_bytes(4, "big") + bytes([len(data)]) + data + END


class ATFrameParser:
    """Splits the adapter's byte stream into frames, skipping whatever is not a well-formed frame.

    Pure and time-free: ``feed`` any chunking of a stream and the same frames come out.
    Accounting: every byte fed is in an emitted frame, in ``skipped_bytes``, or ``pending``.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.frames = 0
        self.skipped_bytes = 0  # garbage, truncated frames, rejected candidates
        self.rejected_candidates = 0  # an "AT" that did not start a well-formed frame
        self.unsupported_frames = 0  # of those: well-formed but with flag bits other than extended data
        self._warned_unsupported = False

    @property
    def pending(self) -> bytes:
        """Bytes held back because they may still become a frame."""
        return bytes(self._buffer)

    def reset(self) -> None:
        self.skipped_bytes += len(self._buffer)
        self._buffer.clear()

    def feed(self, chunk: bytes) -> list[ATFrame]:
        """Add bytes from the stream; returns the frames they completed, in order."""
        self._buffer += chunk
        out: list[ATFrame] = []
        buf = self._buffer
        while True:
            start = buf.find(START)
            if start < 0:
                # Keep a trailing "A": it may be the first half of the next "AT".
                keep = 1 if buf.endswith(START[:1]) else 0
                self._skip(len(buf) - keep)
                return out
            self._skip(start)
            if len(buf) < HEADER_LENGTH:
                return out
            length = buf[HEADER_LENGTH - 1]
            if length > MAX_DATA_LENGTH:
                self._reject()
                continue
            end = HEADER_LENGTH + length
            if len(buf) < end + len(END):
                return out
            if buf[end : end + len(END)] != END:
                self._reject()
                continue
            header = int.from_bytes(buf[len(START) : HEADER_LENGTH - 1], "big")
            if header & FLAG_MASK != EXTENDED_DATA_FLAGS:
                # Well formed but not a layout we know; step over its "A" like any other
                # bad candidate, since a real frame may start inside it.
                self.unsupported_frames += 1
                if not self._warned_unsupported:
                    self._warned_unsupported = True
                    log.warning(
                        "AT adapter sent a frame with flag bits 0b%s (header 0x%08X); only 0b100 is understood",
                        f"{header & FLAG_MASK:03b}",
                        header,
                    )
                self._reject()
                continue
            out.append(ATFrame(header >> 3, bytes(buf[HEADER_LENGTH:end])))
            self.frames += 1
            del buf[: end + len(END)]

    def _skip(self, n: int) -> None:
        if n > 0:
            self.skipped_bytes += n
            del self._buffer[:n]

    def _reject(self) -> None:
        # Drop only the "A": the next "AT" may lie inside the rejected candidate.
        self.rejected_candidates += 1
        self._skip(1)


class RobStrideATBus(can.BusABC):
    """python-can bus over one RobStride AT serial adapter (extended-id data frames only).

    :param channel: the serial device, e.g. ``/dev/diyrobot/follower-left``.
    :param bitrate: the CAN bit rate; the adapter runs RobStride's 1 Mbit/s and nothing else is accepted.
    :param baudrate: the serial rate, 115200 to 2000000.
    :param frame_gap_s: least time between two sent frames; the reference driver paces the real arms at
        3 ms (12 ms by default) and back-to-back frames are untested on the adapter.
    :param write_timeout_s: how long one frame may take to be written before the link counts as stuck.
    :param drain_quiet_s: on open, input is discarded until the line has been quiet this long...
    :param drain_timeout_s: ...or until this much time has passed.
    """

    def __init__(
        self,
        channel: str,
        bitrate: int | None = ADAPTER_BITRATE,
        baudrate: int = 921_600,
        *,
        frame_gap_s: float = 0.003,
        write_timeout_s: float = 0.1,
        drain_quiet_s: float = 0.15,
        drain_timeout_s: float = 2.0,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: object,
    ) -> None:
        if bitrate not in (None, ADAPTER_BITRATE):
            raise can.CanInitializationError(
                f"the RobStride AT adapter runs CAN at {ADAPTER_BITRATE} bit/s and cannot be set to {bitrate}; "
                "no command that changes its rate is known"
            )
        if not MIN_BAUDRATE <= int(baudrate) <= MAX_BAUDRATE:
            raise can.CanInitializationError(f"serial baudrate {baudrate} is outside the adapter's {MIN_BAUDRATE} to {MAX_BAUDRATE}")
        for name, value in (
            ("frame_gap_s", frame_gap_s),
            ("write_timeout_s", write_timeout_s),
            ("drain_quiet_s", drain_quiet_s),
            ("drain_timeout_s", drain_timeout_s),
        ):
            if not value >= 0:
                raise can.CanInitializationError(f"{name} must be >= 0, got {value}")
        self.channel = channel
        self.channel_info = f"RobStride AT adapter on {channel} at {int(baudrate)} baud"
        self.frame_gap_s = float(frame_gap_s)
        self.parser = ATFrameParser()
        self.drained_bytes = 0
        self._ready: deque[tuple[float, ATFrame]] = deque()  # parsed, not yet returned by recv()
        self._send_lock = threading.Lock()
        self._next_send_at = 0.0
        self._closed = False  # BusABC's _is_shutdown only turns False once __init__ has finished
        try:
            # timeout=0: reads return what is there; waiting is done with select() so a
            # per-call timeout never has to reconfigure the port. exclusive: one driver per arm.
            self._serial = serial.Serial(
                port=channel,
                baudrate=int(baudrate),
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=write_timeout_s,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as err:
            busy = getattr(err, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK)  # the exclusive lock is held
            raise can.CanInitializationError(
                f"cannot open the RobStride AT adapter on {channel!r}: {err}; {serial_port_hint(channel, busy)}"
            ) from err
        try:
            self._drain_until_quiet(drain_quiet_s, drain_timeout_s)
        except can.CanOperationError as err:
            self._serial.close()
            raise can.CanInitializationError(f"the RobStride AT adapter on {channel!r} failed while opening: {err}") from err
        super().__init__(channel, can_filters=can_filters, **kwargs)

    # --- receiving ---------------------------------------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            if self._ready:
                return self._message(*self._ready.popleft()), False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if self._wait_readable(remaining):
                chunk = self._read_available()
                arrived = time.time()  # stamped when read, not when a caller gets round to it
                self._ready.extend((arrived, frame) for frame in self.parser.feed(chunk))
            elif deadline is not None:
                return None, False
            if not self._ready and deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _message(self, arrived: float, frame: ATFrame) -> can.Message:
        return can.Message(
            timestamp=arrived,
            arbitration_id=frame.arbitration_id,
            is_extended_id=True,
            dlc=len(frame.data),
            data=frame.data,
            channel=self.channel,
            is_rx=True,
        )

    def _wait_readable(self, timeout: float | None) -> bool:
        self._check_open()
        try:
            readable, _, _ = select.select([self._serial.fileno()], [], [], timeout)
        except (OSError, ValueError, serial.SerialException) as err:
            raise can.CanOperationError(f"RobStride AT adapter on {self.channel}: waiting for input failed: {err}") from err
        return bool(readable)

    def _read_available(self) -> bytes:
        try:
            # A device that is readable but returns nothing has gone (pyserial raises for that).
            return self._serial.read(4096)
        except (serial.SerialException, OSError, ValueError) as err:
            raise can.CanOperationError(f"RobStride AT adapter on {self.channel}: read failed: {err}") from err

    def _drain_until_quiet(self, quiet_s: float, timeout_s: float) -> None:
        """Drop whatever the adapter buffered before we opened it, so no stale reply is taken as fresh."""
        give_up = time.monotonic() + timeout_s
        while True:
            wait = min(quiet_s, give_up - time.monotonic())
            if wait <= 0 or not self._wait_readable(wait):
                break
            self.drained_bytes += len(self._read_available())
        try:
            self._serial.reset_input_buffer()
        except (serial.SerialException, OSError) as err:
            raise can.CanOperationError(f"flushing input failed: {err}") from err
        if self.drained_bytes:
            log.debug("%s: drained %d stale bytes on open", self.channel, self.drained_bytes)

    # --- sending -----------------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Write one frame. The write is bounded by ``write_timeout_s``; ``timeout`` is not used."""
        frame = self._encode(msg)
        with self._send_lock:
            self._check_open()
            wait = self._next_send_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            try:
                written = self._serial.write(frame)
            except (serial.SerialException, OSError, ValueError) as err:
                raise can.CanOperationError(f"RobStride AT adapter on {self.channel}: write failed: {err}") from err
            if written != len(frame):
                raise can.CanOperationError(f"RobStride AT adapter on {self.channel}: wrote {written} of {len(frame)} bytes")
            self._next_send_at = time.monotonic() + self.frame_gap_s

    def _encode(self, msg: can.Message) -> bytes:
        what = f"frame 0x{msg.arbitration_id:X}"
        if not msg.is_extended_id:
            raise UnsupportedFrameError(f"{what}: the RobStride AT adapter only carries extended (29-bit) ids, not standard (11-bit) ones")
        if msg.is_remote_frame:
            raise UnsupportedFrameError(f"{what}: the RobStride AT adapter's frame layout has no remote (RTR) frames")
        if msg.is_error_frame:
            raise UnsupportedFrameError(f"{what}: an error frame cannot be sent")
        if msg.is_fd:
            raise UnsupportedFrameError(f"{what}: the RobStride AT adapter is classic CAN, not CAN FD")
        try:
            return encode_at_frame(msg.arbitration_id, msg.data)
        except ValueError as err:
            raise UnsupportedFrameError(f"{what}: {err}") from None

    # --- lifecycle ---------------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed or not self._serial.is_open:
            raise can.CanOperationError(f"RobStride AT adapter on {self.channel} is closed")

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._closed = True
        try:
            self._serial.close()
        except (serial.SerialException, OSError) as err:  # the device may already be gone
            log.debug("%s: close failed: %s", self.channel, err)

    # No fileno(): frames already parsed and queued here would not wake an asyncio reader,
    # so can.Notifier falls back to its reader thread, which calls recv() in a loop.
