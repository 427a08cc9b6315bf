"""Live event stream: :class:`StationEvent` s of :meth:`StationAccess.subscribe` fanned out to
Server-Sent-Events clients.

Each client has a bounded asyncio queue on the server's loop; the station thread hands an
event over with ``call_soon_threadsafe`` and never waits. A client too slow to keep up loses
its oldest events and gets an ``overflow`` event (it should re-read ``/status``). After each
``unit`` event a ``counters`` event follows (the journal's counters). SSE frames::

    id: <n>
    event: state | unit | fault | event | counters | overflow
    data: {"kind": ..., "time": <wall s>, "data": {...}}

A comment line (``: keep-alive``) is sent every ``keepalive_s`` so proxies and clients see a
live connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from controller.station.access import StationAccess, StationEvent

__all__ = ["EventBroker", "sse_frame"]

log = logging.getLogger(__name__)


def sse_frame(event_id: int, kind: str, doc: dict[str, Any]) -> bytes:
    """One SSE message."""
    return f"id: {event_id}\nevent: {kind}\ndata: {json.dumps(doc)}\n\n".encode()


class EventBroker:
    """Fans ``access``'s events out to SSE clients on ``loop`` (set by :meth:`bind`)."""

    def __init__(self, access: StationAccess, *, queue_size: int = 256,
                 keepalive_s: float = 10.0,
                 counters: Callable[[], dict[str, Any] | None] | None = None) -> None:
        self.access = access
        self.queue_size = queue_size
        self.keepalive_s = keepalive_s
        self.counters = counters
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queues: set[asyncio.Queue[tuple[str, dict[str, Any]]]] = set()
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = asyncio.Event()
        self._unsubscribe = access.subscribe(self._on_event)

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Deliver on ``loop`` (the server's, once it runs)."""
        self._loop = loop

    @property
    def clients(self) -> int:
        """Connected stream clients."""
        with self._lock:
            return len(self._queues)

    def close(self) -> None:
        """Stop listening; open streams end (idempotent)."""
        self._unsubscribe()
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._closed.set)

    # ---- station thread ------------------------------------------------------------------
    def _on_event(self, event: StationEvent) -> None:
        loop = self._loop
        if loop is None or loop.is_closed() or not self.clients:
            return  # nobody listens: no work in the station's thread
        docs = [(event.kind, {"kind": event.kind, "time": event.time, "data": event.data})]
        if event.kind == "unit" and self.counters is not None:
            try:
                counts = self.counters()
            except Exception as exc:  # no job yet
                log.debug("counters for the stream: %s", exc)
                counts = None
            if counts is not None:
                docs.append(("counters", {"kind": "counters", "time": time.time(),
                                          "data": counts}))
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self._deliver, docs)

    # ---- server loop ---------------------------------------------------------------------
    def _deliver(self, docs: list[tuple[str, dict[str, Any]]]) -> None:
        with self._lock:
            queues = list(self._queues)
        for q in queues:
            for item in docs:
                if q.full():
                    with contextlib.suppress(asyncio.QueueEmpty):
                        q.get_nowait()
                    with contextlib.suppress(asyncio.QueueFull):
                        q.put_nowait(("overflow", {"kind": "overflow", "time": time.time(),
                                                   "data": {}}))
                    with contextlib.suppress(asyncio.QueueEmpty):
                        q.get_nowait()
                with contextlib.suppress(asyncio.QueueFull):
                    q.put_nowait(item)

    async def stream(self, first: dict[str, Any] | None = None) -> AsyncIterator[bytes]:
        """SSE bytes for one client: ``first`` as a ``status`` event, then live events,
        until the broker closes or the client goes."""
        q: asyncio.Queue[tuple[str, dict[str, Any]]] = asyncio.Queue(self.queue_size)
        with self._lock:
            self._queues.add(q)
        try:
            yield b"retry: 2000\n\n"
            if first is not None:
                yield sse_frame(next(self._ids), "status",
                                {"kind": "status", "time": time.time(), "data": first})
            closed = asyncio.ensure_future(self._closed.wait())
            getter: asyncio.Future[tuple[str, dict[str, Any]]] | None = None
            try:
                while not self._closed.is_set():
                    getter = asyncio.ensure_future(q.get())
                    done, _ = await asyncio.wait({getter, closed}, timeout=self.keepalive_s,
                                                 return_when=asyncio.FIRST_COMPLETED)
                    if getter in done:
                        kind, doc = getter.result()
                        getter = None
                        yield sse_frame(next(self._ids), kind, doc)
                    elif closed in done:
                        return
                    else:
                        getter.cancel()
                        getter = None
                        yield b": keep-alive\n\n"
            finally:
                closed.cancel()
                if getter is not None:
                    getter.cancel()
        finally:
            with self._lock:
                self._queues.discard(q)
