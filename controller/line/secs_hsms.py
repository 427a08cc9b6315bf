"""Workarounds for secsgem 0.3.0's HSMS layer, shared by the equipment and its tests.

:func:`connect_before_dispatch`: on the passive side ``HsmsProtocol._on_connected`` starts
the dispatcher thread before it moves the connection state to CONNECTED, so a select.req
dispatched in between is answered but its state change fails (``select`` from NOT_CONNECTED)
and the connection never selects (5 of 150 connections here).
"""

from __future__ import annotations

from typing import Any

__all__ = ["connect_before_dispatch"]


def connect_before_dispatch(handler: Any) -> None:
    """Make ``handler`` (a passive secsgem handler, before ``enable``) set its connection
    state to CONNECTED before its dispatcher thread starts (a passive side sends nothing on
    connect, so nothing else changes)."""
    protocol: Any = handler.protocol

    def on_connected(_data: Any) -> None:
        protocol._connected = True
        protocol._connection_state.connect()
        protocol._thread.start()
        protocol.events.fire("connected", {"connection": protocol})

    protocol._on_connected = on_connected  # read when the connection is made, at enable()
