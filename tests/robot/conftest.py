"""Every robot test must close its cameras, control thread and CAN buses."""

import threading
import time

import pytest
from can.interfaces import virtual


@pytest.fixture(autouse=True)
def no_leaks():
    """Fail a test that leaves a CAN bus or a thread open behind it."""
    threads = set(threading.enumerate())
    buses = {ch: len(queues) for ch, queues in virtual.channels.items()}
    yield
    deadline = time.monotonic() + 3.0
    while True:
        left_threads = [t.name for t in threading.enumerate() if t not in threads and t.is_alive()]
        left_buses = {ch: len(q) - buses.get(ch, 0) for ch, q in virtual.channels.items() if len(q) > buses.get(ch, 0)}
        if not left_threads and not left_buses:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"test left open: threads {left_threads}, virtual buses {left_buses}")
        time.sleep(0.05)
