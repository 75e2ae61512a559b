"""The pty null-modem cable (firmware_bridge.rehearsal.serial_cable): bytes cross unchanged both ways, it never blocks, it unplugs."""

from __future__ import annotations

import time

import pytest
import serial

from firmware_bridge.rehearsal.serial_cable import SerialCable


def read_exactly(port: serial.Serial, n: int, timeout_s: float = 2.0) -> bytes:
    data, deadline = b"", time.monotonic() + timeout_s
    while len(data) < n and time.monotonic() < deadline:
        data += port.read(n - len(data))
    return data


def test_bytes_cross_unchanged_both_ways_and_are_counted():
    payload = bytes(range(256)) * 8  # every byte value, control characters included (no line discipline)
    with SerialCable() as cable:
        host, device = (serial.Serial(p, 921_600, timeout=0.1) for p in cable.paths)
        try:
            host.write(payload)
            assert read_exactly(device, len(payload)) == payload
            device.write(b"AT\r\n")
            assert read_exactly(host, 4) == b"AT\r\n"
            assert cable.bytes_carried == (len(payload), 4) and cable.dropped_bytes == 0
        finally:
            host.close()
            device.close()


def test_a_far_end_nobody_reads_drops_bytes_instead_of_blocking_the_relay():
    with SerialCable() as cable:
        host = serial.Serial(cable.paths[0], 921_600, timeout=0.1)
        try:
            chunk = b"x" * 4096
            deadline = time.monotonic() + 5.0
            while cable.dropped_bytes == 0 and time.monotonic() < deadline:
                host.write(chunk)
            assert cable.dropped_bytes > 0  # the far end's buffer filled; the relay went on
            host.write(b"y")  # and still carries: nothing is stuck
        finally:
            host.close()


def test_closing_the_cable_hangs_up_both_ends():
    cable = SerialCable()
    ends = [serial.Serial(p, 921_600, timeout=0.1) for p in cable.paths]
    try:
        cable.close()
        cable.close()  # twice is harmless
        assert cable.closed
        for end in ends:
            with pytest.raises(serial.SerialException):
                end.write(b"AT")
                end.read(1)
    finally:
        for end in ends:
            end.close()
