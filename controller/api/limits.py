"""Per-connection limits: the request head and body must arrive within a read timeout, and a
body may not exceed the body limit.

- :func:`timed_protocol` makes a uvicorn h11 protocol class that closes a connection whose
  request head (request line and headers) has not fully arrived ``read_timeout_s`` after the
  connection opened or after its previous response: an idle or trickling client holds one
  socket, never the server (requests are served concurrently on the event loop).
- :class:`BodyLimit` (ASGI middleware) answers 413 to a body over ``limit`` bytes (declared by
  ``Content-Length`` or counted while read) and 408 to a body that does not arrive within
  ``read_timeout_s``.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import h11
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["BodyLimit", "timed_protocol"]


def timed_protocol(read_timeout_s: float) -> type[H11Protocol]:
    """An :class:`H11Protocol` subclass with a request-head deadline of ``read_timeout_s``."""

    class TimedH11Protocol(H11Protocol):
        _head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:  # asyncio.Transport
            super().connection_made(transport)
            self._arm_head_timer()

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(read_timeout_s, self._head_expired)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_expired(self) -> None:
            self._head_timer = None
            if not self.transport.is_closing():
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._head_timer is not None and self.conn.their_state in (
                    h11.SEND_BODY, h11.DONE, h11.MUST_CLOSE, h11.CLOSED, h11.ERROR):
                self._cancel_head_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

    return TimedH11Protocol


class BodyLimit:
    """ASGI middleware: 413 over ``limit`` bytes, 408 when the body is slower than
    ``read_timeout_s``."""

    def __init__(self, app: ASGIApp, limit: int, read_timeout_s: float) -> None:
        self.app = app
        self.limit = int(limit)
        self.read_timeout_s = float(read_timeout_s)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
        if declared is not None and declared > self.limit:
            if declared <= 16 * self.limit:  # read it, so the client sees the answer
                await self._drain(receive)
            await _reject(send, 413, f"request body of {declared} bytes is over the limit "
                          f"of {self.limit} bytes (api.body_limit_bytes)")
            return
        seen = 0
        body_done = False

        async def limited() -> Message:
            nonlocal seen, body_done
            if body_done:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.read_timeout_s)
            except TimeoutError as exc:
                raise HTTPException(408, f"request body not received within "
                                    f"{self.read_timeout_s:g} s (api.read_timeout_s)") from exc
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise HTTPException(413, f"request body is over the limit of "
                                        f"{self.limit} bytes (api.body_limit_bytes)")
                body_done = not message.get("more_body", False)
            else:
                body_done = True
            return message

        await self.app(scope, limited, send)


    async def _drain(self, receive: Receive) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + self.read_timeout_s
        while True:
            left = end - loop.time()
            if left <= 0:
                return
            try:
                message = await asyncio.wait_for(receive(), left)
            except TimeoutError:
                return
            if message["type"] != "http.request" or not message.get("more_body", False):
                return


async def _reject(send: Send, status: int, error: str) -> None:
    body = json.dumps({"ok": False, "error": error}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})
