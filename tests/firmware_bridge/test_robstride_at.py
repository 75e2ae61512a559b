"""The RobStride AT serial adapter bus, over real pseudo-terminals: real bytes, no mocks.

The bus opens the pty's slave path like it opens /dev/diyrobot/follower-left; the
test plays the adapter on the master fd, reading what the bus wrote and writing what
the adapter would send. Every wait is bounded, so a broken bus fails instead of hanging.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty

import can
import can.interfaces
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.robstride.at_adapter import (
    MAX_EXTENDED_ID,
    ATFrame,
    ATFrameParser,
    RobStrideATBus,
    UnsupportedFrameError,
    encode_at_frame,
)

WAIT_S = 2.0  # the longest any single read may wait for bytes that should come
NOTHING_S = 0.05  # how long "nothing arrives" is watched for

# RobStride "enable motor 1" from host 0xFD: id (3 << 24) | (0xFD << 8) | 1, header (id << 3) | 4.
ENABLE_ID = 0x0300FD01
ENABLE_BYTES = bytes.fromhex("41 54 18 07 e8 0c 08 00 00 00 00 00 00 00 00 0d 0a")
FEEDBACK_ID = 0x0280FD01  # a type-2 status reply from motor 1 to host 0xFD
FEEDBACK_DATA = bytes.fromhex("7f ff 80 00 7f ff 01 2c")
FEEDBACK_BYTES = bytes.fromhex("41 54 14 07 e8 0c 08 7f ff 80 00 7f ff 01 2c 0d 0a")
SHORT_ID, SHORT_DATA = 0x1FFFFFFF, b"\x01\x02\x03"
SHORT_BYTES = bytes.fromhex("41 54 ff ff ff fc 03 01 02 03 0d 0a")


class Adapter:
    """The adapter's side of a pty: ``path`` is what the bus opens, the master fd is the adapter."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing even before the bus configures the port
        self.path = os.ttyname(self._slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]

    def read(self, n: int, timeout: float = WAIT_S) -> bytes:
        got = b""
        deadline = time.monotonic() + timeout
        while len(got) < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.master], [], [], left)[0]:
                break
            got += os.read(self.master, n - len(got))
        return got

    def unplug(self) -> None:
        """The USB cable is pulled: the adapter side goes away."""
        if self.master >= 0:
            os.close(self.master)
            self.master = -1

    def close(self) -> None:
        self.unplug()
        os.close(self._slave)


@contextlib.contextmanager
def adapter_and_bus(**options):
    adapter = Adapter()
    bus = None
    try:
        bus = RobStrideATBus(adapter.path, **{"drain_quiet_s": 0.01, "frame_gap_s": 0.0, **options})
        yield adapter, bus
    finally:
        if bus is not None:
            bus.shutdown()
        adapter.close()


def receive(bus: can.BusABC, n: int, timeout: float = WAIT_S) -> list[can.Message]:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        msg = bus.recv(max(0.0, deadline - time.monotonic()))
        if msg is not None:
            got.append(msg)
    return got


def frames_of(messages: list[can.Message]) -> list[tuple[int, bytes]]:
    assert all(m.is_extended_id and not m.is_remote_frame and m.dlc == len(m.data) for m in messages)
    return [(m.arbitration_id, bytes(m.data)) for m in messages]


def ext(arbitration_id: int, data: bytes = b"", **flags) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True, **flags)


# --- the frame format, byte for byte --------------------------------------------------------------------


def test_encode_matches_hand_written_bytes():
    assert encode_at_frame(ENABLE_ID, bytes(8)) == ENABLE_BYTES
    assert encode_at_frame(FEEDBACK_ID, FEEDBACK_DATA) == FEEDBACK_BYTES
    assert encode_at_frame(SHORT_ID, SHORT_DATA) == SHORT_BYTES
    assert encode_at_frame(0, b"") == bytes.fromhex("41 54 00 00 00 04 00 0d 0a")
    assert len(ENABLE_BYTES) == 17


def test_encode_refuses_what_the_format_cannot_hold():
    with pytest.raises(ValueError, match="29-bit"):
        encode_at_frame(MAX_EXTENDED_ID + 1, b"")
    with pytest.raises(ValueError, match="at most 8"):
        encode_at_frame(1, bytes(9))


def test_sent_frame_is_exactly_the_adapters_bytes():
    with adapter_and_bus() as (adapter, bus):
        bus.send(ext(ENABLE_ID, bytes(8)))
        assert adapter.read(len(ENABLE_BYTES)) == ENABLE_BYTES
        bus.send(ext(SHORT_ID, SHORT_DATA))
        assert adapter.read(len(SHORT_BYTES)) == SHORT_BYTES
        assert adapter.read(1, timeout=NOTHING_S) == b""  # and nothing else


def test_frames_from_the_adapter_are_received():
    with adapter_and_bus() as (adapter, bus):
        adapter.write(FEEDBACK_BYTES + SHORT_BYTES)
        got = receive(bus, 2)
        assert frames_of(got) == [(FEEDBACK_ID, FEEDBACK_DATA), (SHORT_ID, SHORT_DATA)]
        assert got[0].channel == adapter.path and got[0].is_rx
        assert bus.recv(NOTHING_S) is None
        assert bus.parser.skipped_bytes == 0


# --- resynchronizing on garbage ---------------------------------------------------------------------------

GOOD = [(FEEDBACK_ID, FEEDBACK_DATA), (SHORT_ID, SHORT_DATA)]
GOOD_BYTES = FEEDBACK_BYTES + SHORT_BYTES


@pytest.mark.parametrize(
    "garbage",
    [
        pytest.param(b"\x00", id="stray-byte"),
        pytest.param(b"A\xffAAT", id="false-starts"),
        pytest.param(ENABLE_BYTES[:10], id="truncated-frame"),
        pytest.param(ENABLE_BYTES[:-2] + b"\r\r", id="bad-terminator"),
        pytest.param(ENABLE_BYTES[:-1], id="missing-last-byte"),
        pytest.param(b"AT\x00\x00\x00\x0c\x09" + bytes(9) + b"\r\n", id="impossible-length"),
        pytest.param(ENABLE_BYTES[:8] + b"\x55" + ENABLE_BYTES[8:], id="byte-inserted-inside"),
        pytest.param(bytes.fromhex("41 54 00 00 00 08 01 00 0d 0a"), id="unknown-flag-bits"),
    ],
)
def test_garbage_before_between_and_after_frames_is_skipped(garbage):
    with adapter_and_bus() as (adapter, bus):
        adapter.write(garbage + FEEDBACK_BYTES + garbage + SHORT_BYTES + garbage + GOOD_BYTES)
        assert frames_of(receive(bus, 4)) == GOOD + GOOD
        assert bus.recv(NOTHING_S) is None
        assert bus.parser.skipped_bytes > 0


def test_unknown_flag_bits_are_counted_not_delivered_and_logged_once(caplog):
    odd = bytes.fromhex("41 54 00 00 00 0e 01 00 0d 0a")  # flags 0b110: a layout nobody has confirmed
    with adapter_and_bus() as (adapter, bus), caplog.at_level("WARNING", logger="firmware_bridge.robstride.at_adapter"):
        adapter.write(odd + FEEDBACK_BYTES + odd + SHORT_BYTES)
        assert frames_of(receive(bus, 2)) == GOOD
        assert bus.parser.unsupported_frames == 2
    warnings = [r.getMessage() for r in caplog.records if r.name == "firmware_bridge.robstride.at_adapter"]
    assert len(warnings) == 1 and "0b110" in warnings[0] and "0x0000000E" in warnings[0]


@pytest.mark.parametrize("split", [1, 2, 5, 6, 7, 12, 16])
def test_a_partial_frame_completed_later_arrives(split):
    with adapter_and_bus() as (adapter, bus):
        adapter.write(FEEDBACK_BYTES[:split])
        assert bus.recv(NOTHING_S) is None
        adapter.write(FEEDBACK_BYTES[split:])
        assert frames_of(receive(bus, 1)) == [(FEEDBACK_ID, FEEDBACK_DATA)]
        assert bus.parser.skipped_bytes == 0


# --- properties of the stream parser ----------------------------------------------------------------------

ids = st.integers(0, MAX_EXTENDED_ID)
payloads = st.binary(max_size=8)
frames = st.lists(st.builds(ATFrame, ids, payloads), max_size=12)
# Garbage without an "A" can never open a false frame, so every byte of it must be skipped exactly.
no_start_garbage = st.binary(max_size=24).map(lambda b: b.replace(b"A", b"B"))


def chunked(stream: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(stream) + 1) for c in cuts})
    return [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)])]


def parse(chunks: list[bytes]) -> tuple[list[ATFrame], ATFrameParser]:
    parser = ATFrameParser()
    out = []
    for chunk in chunks:
        out.extend(parser.feed(chunk))
    return out, parser


def accounted(stream: bytes, out: list[ATFrame], parser: ATFrameParser) -> bool:
    delivered = sum(len(encode_at_frame(f.arbitration_id, f.data)) for f in out)
    return delivered + parser.skipped_bytes + len(parser.pending) == len(stream)


@settings(max_examples=300, deadline=None, database=None)
@given(frames=frames, cuts=st.lists(st.integers(0, 10_000), max_size=20))
def test_encode_then_parse_round_trips_under_any_chunking(frames, cuts):
    stream = b"".join(encode_at_frame(f.arbitration_id, f.data) for f in frames)
    out, parser = parse(chunked(stream, cuts))
    assert out == frames
    assert parser.skipped_bytes == 0 and parser.pending == b""


@settings(max_examples=300, deadline=None, database=None)
@given(frames=frames, data=st.data(), cuts=st.lists(st.integers(0, 10_000), max_size=20))
def test_garbage_interleaved_anywhere_between_frames_is_skipped_exactly(frames, data, cuts):
    gaps = [data.draw(no_start_garbage) for _ in range(len(frames) + 1)]
    stream = gaps[0] + b"".join(encode_at_frame(f.arbitration_id, f.data) + g for f, g in zip(frames, gaps[1:]))
    out, parser = parse(chunked(stream, cuts))
    assert out == frames
    assert parser.skipped_bytes == sum(map(len, gaps)) and parser.pending == b""


def frame_fragment(frame: ATFrame, cut: int, corrupt: int) -> bytes:
    """A frame truncated, or with one byte changed: what a glitching line leaves behind."""
    raw = bytearray(encode_at_frame(frame.arbitration_id, frame.data))
    raw[corrupt % len(raw)] ^= 0xA5
    return bytes(raw[: cut % (len(raw) + 1)])


any_garbage = st.lists(
    st.one_of(st.binary(max_size=20), st.builds(frame_fragment, st.builds(ATFrame, ids, payloads), st.integers(0, 17), st.integers(0, 16))),
    max_size=6,
).map(b"".join)
QUIET = bytes(17)  # longer than any frame, with no "A" and no "\r": closes whatever the garbage opened


@settings(max_examples=300, deadline=None, database=None)
@given(garbage=any_garbage, frames=frames, cuts=st.lists(st.integers(0, 10_000), max_size=20))
def test_after_any_garbage_and_a_frame_length_of_quiet_every_frame_arrives(garbage, frames, cuts):
    stream = garbage + QUIET + b"".join(encode_at_frame(f.arbitration_id, f.data) for f in frames)
    out, parser = parse(chunked(stream, cuts))
    assert out[len(out) - len(frames) :] == frames  # garbage may itself hold well-formed frames before them
    assert accounted(stream, out, parser) and parser.pending == b""


@settings(max_examples=300, deadline=None, database=None)
@given(stream=st.one_of(st.binary(max_size=200), any_garbage), cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_any_byte_stream_parses_the_same_however_it_is_chunked(stream, cuts):
    whole, parser_whole = parse([stream])
    pieces, parser_pieces = parse(chunked(stream, cuts))
    assert pieces == whole
    assert all(0 <= f.arbitration_id <= MAX_EXTENDED_ID and len(f.data) <= 8 for f in whole)
    assert accounted(stream, whole, parser_whole) and accounted(stream, pieces, parser_pieces)
    assert len(parser_pieces.pending) < 17  # held back only while it may still become a frame


def test_round_trip_with_garbage_over_a_real_pty():
    @settings(max_examples=20, deadline=None, database=None)
    @given(frames=st.lists(st.builds(ATFrame, ids, payloads), min_size=1, max_size=8), data=st.data())
    def check(frames, data):
        gaps = [data.draw(no_start_garbage) for _ in frames]
        with adapter_and_bus() as (adapter, bus):
            for frame, gap in zip(frames, gaps):
                adapter.write(gap + encode_at_frame(frame.arbitration_id, frame.data))
            assert frames_of(receive(bus, len(frames))) == [(f.arbitration_id, f.data) for f in frames]
            assert bus.parser.skipped_bytes == sum(map(len, gaps))
            for frame in frames:  # and the other way
                bus.send(ext(frame.arbitration_id, frame.data))
            expected = b"".join(encode_at_frame(f.arbitration_id, f.data) for f in frames)
            assert adapter.read(len(expected)) == expected

    check()


# --- what the bus refuses ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "why"),
    [
        pytest.param(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False), "standard", id="standard-id"),
        pytest.param(ext(0x123, is_remote_frame=True, dlc=8), "remote", id="remote"),
        pytest.param(ext(0x123, is_error_frame=True), "error frame", id="error-frame"),
        pytest.param(ext(0x123, bytes(12), is_fd=True), "FD", id="fd"),
        pytest.param(ext(MAX_EXTENDED_ID + 1), "29-bit", id="id-too-large"),
    ],
)
def test_frames_the_adapter_cannot_carry_are_refused_and_nothing_is_written(msg, why):
    with adapter_and_bus() as (adapter, bus):
        with pytest.raises(UnsupportedFrameError, match=why) as refused:
            bus.send(msg)
        assert isinstance(refused.value, can.CanError) and not isinstance(refused.value, can.CanOperationError)
        assert adapter.read(1, timeout=NOTHING_S) == b""


def test_open_refuses_a_bitrate_the_adapter_cannot_run():
    adapter = Adapter()
    try:
        with pytest.raises(can.CanInitializationError, match="1000000"):
            RobStrideATBus(adapter.path, bitrate=500_000)
        with pytest.raises(can.CanInitializationError, match="baudrate"):
            RobStrideATBus(adapter.path, baudrate=9600)
    finally:
        adapter.close()


def test_open_of_a_missing_port_fails_clearly():
    with pytest.raises(can.CanInitializationError, match="/dev/diyrobot-test-missing"):
        RobStrideATBus("/dev/diyrobot-test-missing", drain_quiet_s=0.0)


def test_one_arm_port_cannot_be_opened_twice():
    with adapter_and_bus() as (adapter, _bus):
        with pytest.raises(can.CanInitializationError, match="cannot open"):
            RobStrideATBus(adapter.path, drain_quiet_s=0.0)


# --- open, pacing, link failure ---------------------------------------------------------------------------


def test_bytes_buffered_before_open_are_drained_not_delivered():
    adapter = Adapter()
    try:
        adapter.write(ENABLE_BYTES * 3 + ENABLE_BYTES[:5])  # stale replies and a torn one
        time.sleep(0.05)
        with RobStrideATBus(adapter.path, drain_quiet_s=0.02, frame_gap_s=0.0) as bus:
            adapter.write(FEEDBACK_BYTES)
            assert frames_of(receive(bus, 1)) == [(FEEDBACK_ID, FEEDBACK_DATA)]
            assert bus.recv(NOTHING_S) is None
    finally:
        adapter.close()


def test_frames_are_paced_by_frame_gap():
    with adapter_and_bus(frame_gap_s=0.02) as (adapter, bus):
        start = time.monotonic()
        for k in range(4):
            bus.send(ext(k, bytes(8)))
        assert time.monotonic() - start >= 3 * 0.02
        assert adapter.read(4 * 17) == b"".join(encode_at_frame(k, bytes(8)) for k in range(4))


def test_the_default_gap_is_a_few_milliseconds():
    adapter = Adapter()
    try:
        with RobStrideATBus(adapter.path, drain_quiet_s=0.01) as bus:
            assert 0.002 <= bus.frame_gap_s <= 0.012
    finally:
        adapter.close()


def test_an_unplugged_adapter_raises_on_recv_and_send():
    with adapter_and_bus() as (adapter, bus):
        adapter.unplug()
        start = time.monotonic()
        with pytest.raises(can.CanOperationError, match="read failed"):
            bus.recv(WAIT_S)
        with pytest.raises(can.CanOperationError, match="write failed"):
            bus.send(ext(ENABLE_ID, bytes(8)))
        assert time.monotonic() - start < WAIT_S / 2  # raised, did not sit out the timeout


def test_a_recv_blocked_forever_wakes_with_an_error_when_the_adapter_is_unplugged():
    errors: list[BaseException] = []
    with adapter_and_bus() as (adapter, bus):

        def wait_forever():
            try:
                bus.recv(None)
            except BaseException as err:  # noqa: BLE001 - handed to the test thread
                errors.append(err)

        reader = threading.Thread(target=wait_forever, name="robstride-at-test-reader")
        reader.start()
        time.sleep(NOTHING_S)
        adapter.unplug()
        reader.join(WAIT_S)
        assert not reader.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], can.CanOperationError)


def test_a_stuck_link_times_out_the_write_instead_of_blocking():
    with adapter_and_bus(write_timeout_s=0.05) as (_adapter, bus):  # the adapter stops reading
        with pytest.raises(can.CanOperationError, match="write failed"):
            for _ in range(100_000):
                bus.send(ext(ENABLE_ID, bytes(8)))


def test_send_and_recv_after_shutdown_raise():
    with adapter_and_bus() as (_adapter, bus):
        bus.shutdown()
        bus.shutdown()  # twice is fine
        with pytest.raises(can.CanOperationError, match="closed"):
            bus.send(ext(ENABLE_ID))
        with pytest.raises(can.CanOperationError, match="closed"):
            bus.recv(0.0)


# --- as a python-can interface ----------------------------------------------------------------------------


def test_can_bus_finds_the_interface_through_its_entry_point():
    assert can.interfaces.BACKENDS["robstride_at"] == ("firmware_bridge.robstride.at_adapter", "RobStrideATBus")
    adapter = Adapter()
    try:
        with can.Bus(interface="robstride_at", channel=adapter.path, bitrate=1_000_000, drain_quiet_s=0.01) as bus:
            assert isinstance(bus, RobStrideATBus)
            bus.send(ext(ENABLE_ID, bytes(8)))
            assert adapter.read(17) == ENABLE_BYTES
            adapter.write(FEEDBACK_BYTES)
            assert frames_of(receive(bus, 1)) == [(FEEDBACK_ID, FEEDBACK_DATA)]
    finally:
        adapter.close()


def test_filters_apply_to_received_frames():
    with adapter_and_bus(can_filters=[{"can_id": SHORT_ID, "can_mask": MAX_EXTENDED_ID, "extended": True}]) as (adapter, bus):
        adapter.write(FEEDBACK_BYTES + SHORT_BYTES)
        assert frames_of(receive(bus, 1)) == [(SHORT_ID, SHORT_DATA)]
        assert bus.recv(NOTHING_S) is None


@contextlib.contextmanager
def null_modem(a: Adapter, b: Adapter):
    """Copies bytes between two adapters' master sides, so two buses talk like two nodes on one cable."""
    stop = threading.Event()

    def relay():
        ends = {a.master: b.master, b.master: a.master}
        while not stop.is_set():
            for fd in select.select(list(ends), [], [], 0.01)[0]:
                data = os.read(fd, 4096)
                view = memoryview(data)
                while view:
                    view = view[os.write(ends[fd], view) :]

    thread = threading.Thread(target=relay, name="robstride-at-test-null-modem")
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(WAIT_S)


def test_two_buses_talk_through_a_null_modem():
    a, b = Adapter(), Adapter()
    try:
        with (
            RobStrideATBus(a.path, drain_quiet_s=0.01, frame_gap_s=0.0) as left,
            RobStrideATBus(b.path, drain_quiet_s=0.01, frame_gap_s=0.0) as right,
            null_modem(a, b),
        ):
            sent = [(k * 0x10101, bytes(range(k))) for k in range(9)]
            for arbitration_id, data in sent:
                left.send(ext(arbitration_id, data))
            assert frames_of(receive(right, len(sent))) == sent
            right.send(ext(ENABLE_ID, bytes(8)))
            assert frames_of(receive(left, 1)) == [(ENABLE_ID, bytes(8))]
    finally:
        a.close()
        b.close()
