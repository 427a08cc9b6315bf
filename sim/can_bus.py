"""The simulated CAN bus: a frame router shared by every attached port, in one process.

:class:`CanHub` relays each frame sent by one port to every other port, like a physical bus
(a sender does not hear its own frame). Ports are the in-process python-can bus the simulated
drives use (:class:`HubBus`), each socketcand TCP client (``sim/can_hub.py``) and the SLCAN
adapter (``sim/slcan_adapter.py``). The fault board may drop a frame: then no port gets it.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import can

from sim.faults import FaultBoard

Deliver = Callable[[can.Message], None]


class CanHub:
    """Frame router. ``attach`` a delivery callback, get a port id to send from."""

    def __init__(self, faults: FaultBoard | None = None, bitrate: int = 500_000) -> None:
        self.faults = faults
        self.bitrate = bitrate
        self._lock = threading.Lock()
        self._ports: dict[int, Deliver] = {}
        self._ids = itertools.count(1)
        self.frames_relayed = 0
        self.frames_dropped = 0

    def attach(self, deliver: Deliver) -> int:
        """Add a port; ``deliver(msg)`` is called (from the sender's thread) for each frame."""
        with self._lock:
            port = next(self._ids)
            self._ports[port] = deliver
            return port

    def detach(self, port: int) -> None:
        with self._lock:
            self._ports.pop(port, None)

    def send(self, msg: can.Message, source: int) -> bool:
        """Relay ``msg`` from port ``source`` to all other ports; False if the frame was lost."""
        if self.faults is not None and self.faults.drop_can_frame():
            self.frames_dropped += 1
            return False
        with self._lock:
            targets = [d for p, d in self._ports.items() if p != source]
            self.frames_relayed += 1
        if msg.timestamp == 0.0:
            msg.timestamp = time.time()
        for deliver in targets:
            deliver(msg)
        return True


class HubBus(can.BusABC):
    """A python-can bus on a :class:`CanHub` (in-process, thread-safe; the drives use it)."""

    def __init__(self, hub: CanHub, channel: str = "sim-can", **kwargs: Any) -> None:
        self._hub = hub
        self._queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._port = hub.attach(self._queue.put)
        self.channel_info = f"chipcell sim CAN hub port {self._port}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        out = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            dlc=msg.dlc,
            data=bytes(msg.data),
            channel=self.channel_info,
        )
        self._hub.send(out, self._port)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._queue.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        self._hub.detach(self._port)
        super().shutdown()
