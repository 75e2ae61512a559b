"""Running a policy server: in the foreground until Ctrl-C (``kinrt-edge serve``), or on a thread of its own (the tests,
the latency bench), each with its own asyncio event loop."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable


async def _serve(server, host: str, port: int, on_ready: Callable[[int], None] | None) -> None:
    bound = await server.start(host, port)
    if on_ready is not None:
        on_ready(bound)
    try:
        await asyncio.Event().wait()  # until cancelled (Ctrl-C)
    finally:
        await server.stop()


def serve_forever(server, host: str, port: int, on_ready: Callable[[int], None] | None = None) -> None:
    """Serve until Ctrl-C; KeyboardInterrupt comes out after the server has closed its connections."""
    asyncio.run(_serve(server, host, port, on_ready))


class BackgroundServer:
    """``with BackgroundServer(server) as running: running.port`` serves on 127.0.0.1 from a daemon thread."""

    def __init__(self, server, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self.port = server, host, port
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="kinrt-serve-loop", daemon=True)

    def start(self) -> BackgroundServer:
        self._thread.start()
        self.port = asyncio.run_coroutine_threadsafe(self.server.start(self.host, self.port), self._loop).result(timeout=30)
        return self

    def stop(self) -> None:
        if self._thread.is_alive():
            asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(timeout=30)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=30)
        self._loop.close()

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
