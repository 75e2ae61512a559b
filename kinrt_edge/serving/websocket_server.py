"""openpi's websocket policy protocol, served by the edge runtime: an unmodified openpi-client talks to it.

    connect ws://HOST:PORT        <- the metadata map (msgpack), once
    -> observation (msgpack-numpy) <- {"actions": (H, D), ..., "server_timing": {"infer_ms", "prev_total_ms" after the first}}
    GET /healthz                  <- 200 "OK" (plain HTTP, no websocket, no key needed)

With an API key (``serve --api-key``, kinrt_edge/core/api_key.py) a handshake without the header
``Authorization: Api-Key KEY``, or with another key, is answered HTTP 401 and never becomes a websocket.

A request that cannot be served is answered with one text frame ``"error: <what is wrong>"`` (openpi-client raises it
as a RuntimeError) and the connection stays open for the next one; openpi's own server closes it instead. A message
above ``limits.max_message_bytes`` is refused by the websocket layer itself at its frame header: the connection is closed
with code 1009 ("message too big"), the rest of the message read at the connection's byte rate and dropped, and the
server goes on. Each connection reads within its byte rate (``read_budget``, ``PacedConnection``) and holds at most one
message unread, so a faster client waits with its bytes in its own socket. Each connection decodes and checks its
messages in a thread of its own, so a message that is slow to refuse delays only its own connection; the inference
worker gets only checked requests.
"""

from __future__ import annotations

import asyncio
import http
import logging
import time
from concurrent.futures import ThreadPoolExecutor

import websockets
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.frames import CloseCode

from kinrt_edge.core.api_key import SCHEME, authorization_matches
from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb
from kinrt_edge.serving.read_budget import ReadBudget, ReadLimits
from kinrt_edge.serving.request import Request
from kinrt_edge.serving.service import PolicyService, RequestError

log = logging.getLogger("kinrt_edge.serving")
DRAIN_LIMIT_S = 10.0  # how long the rest of a message refused as too big is read before its connection is dropped


class PacedConnection(ServerConnection):
    """A websocket connection that reads within its byte rate (``read_budget``): after each piece the transport
    delivers, reading pauses for as long as the budget is in debt, so a client that sends faster waits with its bytes
    in its own socket. The rest of a message refused as too big is read the same way (websockets reads and drops it
    until the client closes, and a client reads the close frame, 1009, only once its send is done); past
    ``DRAIN_LIMIT_S`` that connection is dropped."""

    def __init__(self, *args, budget: ReadBudget, **kwargs):
        super().__init__(*args, **kwargs)
        self.budget, self.refused_at = budget, None
        self._queue_full = self._paced = False

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        # websockets pauses reading while a message waits unread (max_queue); reading resumes only when neither the
        # queue nor the budget holds it
        self.recv_messages.pause, self.recv_messages.resume = self._hold_for_queue, self._release_for_queue

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.transport.is_closing():
            return
        sent = self.protocol.close_sent
        if sent is not None and sent.code == CloseCode.MESSAGE_TOO_BIG:
            self.refused_at = self.refused_at or self.loop.time()
            if self.loop.time() - self.refused_at > DRAIN_LIMIT_S:
                self.transport.abort()
                return
        delay = self.budget.delay_for(len(data))
        if delay > 0:
            self._paced = True
            self._apply()
            self.loop.call_later(delay, self._end_pacing)

    def _hold_for_queue(self) -> None:
        self._queue_full = True
        self._apply()

    def _release_for_queue(self) -> None:
        self._queue_full = False
        self._apply()

    def _end_pacing(self) -> None:
        self._paced = False
        self._apply()

    def _apply(self) -> None:
        if self.transport.is_closing():
            return
        if self._queue_full or self._paced:
            self.transport.pause_reading()
        else:
            self.transport.resume_reading()


class WebsocketPolicyServer:
    protocol = "openpi"

    def __init__(self, service: PolicyService, limits: ReadLimits = ReadLimits(), api_key: str | None = None):
        self.service, self.limits, self.api_key = service, limits, api_key
        self._server: Server | None = None

    async def start(self, host: str, port: int) -> int:
        """Listen; returns the port (0 picks a free one)."""
        self._server = await serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=self.limits.max_message_bytes,
            max_queue=1,  # reading pauses while a message waits unread
            create_connection=self._connection,  # reads within the connection's byte rate
            process_request=self._process_request,
        )
        return self._server.sockets[0].getsockname()[1]

    def _connection(self, *args, **kwargs) -> PacedConnection:
        return PacedConnection(*args, budget=self.limits.budget(), **kwargs)

    def _process_request(self, connection: ServerConnection, request):
        """Before the handshake: the health check, and the API key (None: go on with the handshake)."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None and not authorization_matches(request.headers.get_all("Authorization"), self.api_key):
            log.warning("refused a handshake from %s: no valid API key", connection.remote_address)
            response = connection.respond(http.HTTPStatus.UNAUTHORIZED, f"this server needs the header 'Authorization: {SCHEME} KEY'\n")
            response.headers["WWW-Authenticate"] = SCHEME
            return response
        return None

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()  # closes the open connections too (1001 going away)
            await self._server.wait_closed()

    def _decode(self, message: bytes | str) -> Request:
        """A message -> the checked request (in the connection's thread)."""
        if isinstance(message, str):
            raise RequestError("send the observation as a binary msgpack frame, not text")
        return self.service.prepare(unpackb(message))

    async def _handle(self, ws: PacedConnection) -> None:
        peer = ws.remote_address
        log.info("client %s connected", peer)
        decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kinrt-decode")
        loop = asyncio.get_running_loop()
        prev_total_ms = None
        try:
            await ws.send(packb(self.service.metadata))
            while True:
                message = await ws.recv()
                start = time.perf_counter()
                try:
                    reply = await self.service.infer_async(await loop.run_in_executor(decoder, self._decode, message))
                except (ObservationError, RequestError) as err:
                    await ws.send(f"error: {err}")
                    ws.budget.refuse()  # paid in the reading of the next message
                    continue
                except Exception as err:  # a message no check foresaw: one error reply, the connection goes on
                    log.exception("message failed")
                    await ws.send(f"error: internal error on this message ({type(err).__name__}); the connection goes on")
                    ws.budget.refuse()
                    continue
                if prev_total_ms is not None:  # openpi's figure: the previous request, receive to sent
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                await ws.send(packb(reply))
                prev_total_ms = (time.perf_counter() - start) * 1e3
        except websockets.ConnectionClosed as closed:
            log.info("client %s disconnected (%s)", peer, closed)
        finally:
            decoder.shutdown(wait=False, cancel_futures=True)
