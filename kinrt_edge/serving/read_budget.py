"""What one connection may make the server read: a message size limit, and a byte rate.

Receiving costs the server's CPU whether the message is served or refused: two clients sending large messages back to
back over a fast link keep the server's core busy receiving (BENCHMARKS.md, "Serving"), and a well-behaved client's
inference waits beside them. Each connection therefore reads at most ``bytes_per_s`` once it has spent its burst
(one request, up to 4 MiB), piece by piece, so even one large message arrives at the rate rather than
in one rush: a robot's requests (a few hundred KB to a few MB, one per chunk) stay within it, while a client that sends
more is slowed to that rate, its bytes left in its own socket buffer. The server's cost of any one client is bounded
by the rate, not by the client's link.

A refused message costs its connection a whole burst, since small bad requests sent back to back cost the server per
message, not per byte; a client whose requests are served never pays it.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

MIB = 1 << 20
DEFAULT_MAX_MESSAGE_BYTES = 16 * MIB  # four 640x480 cameras sent raw are under 4 MiB, as base64 JSON under 5 MiB
DEFAULT_READ_BYTES_PER_S = 16 * MIB  # 37 requests a second of three raw 224x224 cameras (as openpi clients send them)
MAX_BURST_BYTES = 4 * MIB  # read at once: a request of four raw 640x480 cameras
READ_PIECE = 1 << 18  # the pacing step


@dataclass(frozen=True)
class ReadLimits:
    """A server's limits for each of its connections."""

    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES  # larger messages are refused at their header
    bytes_per_s: float = DEFAULT_READ_BYTES_PER_S

    def budget(self) -> ReadBudget:
        """A new connection's budget: a burst of one request (up to ``MAX_BURST_BYTES``), then the rate."""
        return ReadBudget(self.bytes_per_s, min(self.max_message_bytes, MAX_BURST_BYTES))


class ReadBudget:
    """A token bucket of bytes for one connection: ``await spend(n)`` before reading ``n`` bytes returns at once while
    the bucket holds them, else after the time the rate needs to refill what is missing."""

    def __init__(self, bytes_per_s: float, burst: int):
        if bytes_per_s <= 0 or burst <= 0:
            raise ValueError(f"a read budget needs a positive rate and burst, got {bytes_per_s} B/s and {burst} B")
        self.bytes_per_s, self.burst = float(bytes_per_s), int(burst)
        self._tokens, self._stamp = float(burst), time.monotonic()

    def delay_for(self, n: int) -> float:
        """Spend ``n`` bytes now (the bucket may go into debt); the seconds to wait before reading them."""
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._stamp) * self.bytes_per_s) - n
        self._stamp = now
        return max(0.0, -self._tokens / self.bytes_per_s)

    def refuse(self) -> float:
        """Charge a refused message a whole burst; the seconds to wait before the next is read."""
        return self.delay_for(self.burst)

    async def spend(self, n: int) -> None:
        """Wait until ``n`` more bytes may be read."""
        delay = self.delay_for(n)
        if delay > 0:
            await asyncio.sleep(delay)
