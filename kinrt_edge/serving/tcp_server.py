"""The DIYRobot's TCP policy protocol (``serve --protocol diyrobot-tcp``; the wire is in ``diyrobot_wire``).

Every request gets one reply, in order; a bad request gets ``{"ok": false, "error": ...}`` and the connection goes
on. A frame longer than ``limits.max_message_bytes`` gets its error reply as soon as its header is read; its body is then
read and dropped piece by piece (never held), so the stream stays in step and the connection goes on. Every body,
served or dropped, is read piece by piece within the connection's byte rate (``read_budget``). Each connection decodes
and checks its messages in a thread of its own (the event loop only moves bytes), so a message that is slow to refuse
delays only its own connection; the inference worker gets only checked requests.

With an API key (``serve --api-key``, kinrt_edge/core/api_key.py) a connection's first message must be
``{"cmd": "auth", "api_key": "KEY"}``, answered ``{"ok": true}``; any other first message (another key, another cmd, a
frame over 64 KiB, not JSON) gets ``{"ok": false, "error": ...}`` and the connection is closed. Without a key, "auth"
is answered ``{"ok": true}`` too, so one client works with both.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor

from kinrt_edge.core.api_key import key_matches
from kinrt_edge.core.errors import ObservationError
from kinrt_edge.serving.diyrobot_wire import HEADER, decode_observation, frame, parse_message
from kinrt_edge.serving.read_budget import READ_PIECE, ReadBudget, ReadLimits
from kinrt_edge.serving.request import Request
from kinrt_edge.serving.service import PolicyService, RequestError

log = logging.getLogger("kinrt_edge.serving")
AUTH_MESSAGE_BYTES = 64 << 10  # a client that has not given the key cannot make the server read more than this
NEEDS_KEY = 'this server needs its API key: send {"cmd": "auth", "api_key": "..."} first'


async def _read_paced(reader: asyncio.StreamReader, length: int, budget: ReadBudget, keep: bool = True) -> bytes:
    """``length`` bytes, a piece at a time within the connection's byte rate; with ``keep=False`` each piece is dropped
    as it comes (an oversized body costs its connection time, not the server's memory)."""
    pieces = []
    while length > 0:
        piece = await reader.read(min(length, READ_PIECE))
        if not piece:
            raise asyncio.IncompleteReadError(b"", length)
        await budget.spend(len(piece))
        if keep:
            pieces.append(piece)
        length -= len(piece)
    return b"".join(pieces)


class TcpPolicyServer:
    protocol = "diyrobot-tcp"

    def __init__(self, service: PolicyService, limits: ReadLimits = ReadLimits(), api_key: str | None = None):
        self.service, self.limits, self.api_key = service, limits, api_key
        self._server: asyncio.Server | None = None
        self._handlers: set[asyncio.Task] = set()  # one per open connection

    async def start(self, host: str, port: int) -> int:
        self._server = await asyncio.start_server(self._handle, host, port)
        return self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for handler in list(self._handlers):  # one may be waiting for its byte rate, not for its socket
                handler.cancel()
            await asyncio.gather(*self._handlers, return_exceptions=True)
            await self._server.wait_closed()

    def _gives_the_key(self, body: bytes) -> bool:
        try:
            message = parse_message(body)
        except ObservationError:
            return False
        return message["cmd"] == "auth" and key_matches(message.get("api_key"), self.api_key)

    def _decode(self, body: bytes) -> tuple[dict, Request | None]:
        """A message -> itself and, for "predict", the checked request (in the connection's thread)."""
        message = parse_message(body)
        if message["cmd"] != "predict":
            return message, None
        if "obs" not in message:
            raise RequestError('"predict" needs "obs": {"images": ..., "state": ..., "prompt": ...}')
        return message, self.service.prepare(decode_observation(message["obs"]))

    async def _reply(self, message: dict, request: Request | None) -> dict:
        cmd = message["cmd"]
        if cmd == "ping":
            return {"ok": True}
        if cmd == "auth":  # again on a connection that gave the key, or on a server without one
            if self.api_key is not None and not key_matches(message.get("api_key"), self.api_key):
                raise RequestError("that is not this server's API key")
            return {"ok": True}
        if cmd == "metadata":
            return {"ok": True, "metadata": self.service.metadata}
        if cmd != "predict":
            raise RequestError(f'unknown cmd {cmd!r}; send "predict", "metadata", "ping" or "auth"'[:300])
        return {"ok": True, **await self.service.infer_async(request)}

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._handlers.add(asyncio.current_task())
        decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kinrt-decode")
        loop = asyncio.get_running_loop()
        prev_total_ms = None
        authenticated = self.api_key is None
        budget = self.limits.budget()
        try:
            while True:
                try:
                    (length,) = HEADER.unpack(await reader.readexactly(HEADER.size))
                except asyncio.IncompleteReadError:
                    return  # the client hung up between messages
                start = time.perf_counter()
                limit = self.limits.max_message_bytes if authenticated else AUTH_MESSAGE_BYTES
                if length > limit:
                    error = f"a message of {length} bytes is over this server's limit of {limit}"
                    if not authenticated:  # a client without the key is not read further
                        writer.write(frame({"ok": False, "error": f"{error} ({NEEDS_KEY}); closing"}))
                        await writer.drain()
                        return
                    writer.write(frame({"ok": False, "error": f"{error}; send smaller frames (the connection goes on)"}))
                    await writer.drain()
                    await _read_paced(reader, length, budget, keep=False)
                    continue
                body = await _read_paced(reader, length, budget)
                if not authenticated:
                    authenticated = self._gives_the_key(body)
                    writer.write(frame({"ok": True} if authenticated else {"ok": False, "error": f"{NEEDS_KEY}; closing"}))
                    await writer.drain()
                    if authenticated:
                        continue
                    log.warning("refused a connection from %s: no valid API key", writer.get_extra_info("peername"))
                    return
                try:
                    reply = await self._reply(*await loop.run_in_executor(decoder, self._decode, body))
                except (ObservationError, RequestError) as err:
                    reply = {"ok": False, "error": str(err)}
                except Exception as err:  # a message no check foresaw: one error reply, the connection goes on
                    log.exception("message failed")
                    reply = {"ok": False, "error": f"internal error on this message ({type(err).__name__}); the connection goes on"}
                if "server_timing" in reply and prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                writer.write(frame(reply))
                await writer.drain()
                if "server_timing" in reply:
                    prev_total_ms = (time.perf_counter() - start) * 1e3
                if reply["ok"] is False:
                    await asyncio.sleep(budget.refuse())
        except (ConnectionError, asyncio.IncompleteReadError) as err:
            log.info("client disconnected (%s)", err)
        finally:
            decoder.shutdown(wait=False, cancel_futures=True)
            self._handlers.discard(asyncio.current_task())
            writer.close()
