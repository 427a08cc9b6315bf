"""One CAN bus (python-can) and its canopen ``Network``, shared by every node on it.

The interface is config, not code: ``socketcand`` (TCP to a socketcand server such as the sim's
hub), ``slcan`` (a serial USB-CAN adapter, or the sim's emulated one on a pty), ``socketcan``
(kernel CAN on a real Linux machine, e.g. ``can0``) or ``virtual`` (in one process only).
This network produces SYNC every ``sync_period`` s when that is > 0 (the SYNC-driven TPDOs of
the drives depend on it); set 0 when another node is the SYNC producer. Every SYNC brings
TPDOs from every drive, all decoded in Python under the GIL: a shorter period gives fresher
status but costs CPU, and CPU-bound Python threads in the same process delay that decoding.

It also produces the controller's heartbeat (CiA 301: COB-ID 0x700 + ``master_node_id``, one
byte 0x05 = operational) every ``heartbeat_s`` s (0 = none) from :meth:`CanNetwork.open` until
:meth:`CanNetwork.close`, with python-can's periodic send (canopen's ``Network`` has no
heartbeat producer of its own). Drives that consume it (0x1016, written by
:class:`drivers.canopen_axis.CanopenAxis` when its ``watchdog_s`` > 0) fault with EMCY 0x8130
when it stops: the controller died, hung or lost the bus.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from typing import Any

import can
import canopen

from drivers.errors import CommunicationTimeout, DriverConfigError

log = logging.getLogger(__name__)

INTERFACES = ("socketcand", "slcan", "socketcan", "virtual")
HEARTBEAT_COB_BASE = 0x700
NMT_OPERATIONAL = 0x05


class _PartialReadFilter(logging.Filter):
    """python-can's socketcand client logs a WARNING whenever one TCP read ends inside a
    message; it then waits for the rest, which is normal TCP behaviour, not a fault."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Got incomplete message" not in record.getMessage()


_PARTIAL_READ_FILTER = _PartialReadFilter()


def bus_kwargs(interface: str, channel: str, bitrate: int, host: str | None = None,
               port: int | None = None) -> dict[str, Any]:
    """python-can ``Bus`` keyword arguments for one of :data:`INTERFACES`."""
    if interface == "socketcand":
        if host is None or port is None:
            raise DriverConfigError("drivers.can.host", "socketcand needs host and port")
        return {"interface": "socketcand", "channel": channel, "host": host, "port": port,
                "tcp_tune": True}
    if interface == "slcan":
        # sleep_after_open=0: a pty (or a ready adapter) needs no 2 s settling time
        return {"interface": "slcan", "channel": channel, "bitrate": bitrate,
                "sleep_after_open": 0}
    if interface == "socketcan":
        return {"interface": "socketcan", "channel": channel}
    if interface == "virtual":
        return {"interface": "virtual", "channel": channel, "bitrate": bitrate}
    raise DriverConfigError("drivers.can.interface",
                            f"must be one of {', '.join(INTERFACES)}, got {interface!r}")


def _send_thread(task: Any) -> threading.Thread | None:
    """The send thread of a periodic task: canopen's ``PeriodicMessageTask`` wraps python-can's
    cyclic task (its ``_task``), which owns the thread."""
    for candidate in (task, getattr(task, "_task", None)):
        thread = getattr(candidate, "thread", None)
        if isinstance(thread, threading.Thread):
            return thread
    return None


class CanNetwork:
    """A canopen ``Network`` on one python-can bus; ``network`` is usable after :meth:`open`.

    ``sync_period`` (s, 0 = no SYNC) and ``heartbeat_s`` (s, 0 = no heartbeat) are the periods
    of the SYNC and heartbeat this network produces; ``master_node_id`` (1..127) is the
    controller's node id in its heartbeat COB-ID.
    """

    def __init__(self, interface: str, channel: str, *, bitrate: int = 500_000,
                 host: str | None = None, port: int | None = None,
                 sync_period: float = 0.01, heartbeat_s: float = 0.1,
                 master_node_id: int = 127, name: str = "can") -> None:
        if not 0.0 <= heartbeat_s <= 65.535:
            raise DriverConfigError("drivers.can.heartbeat_s",
                                    f"must be 0 (off) .. 65.535 s, got {heartbeat_s}")
        if not 1 <= master_node_id <= 127:
            raise DriverConfigError("drivers.can.master_node_id",
                                    f"must be 1..127, got {master_node_id}")
        self.kwargs = bus_kwargs(interface, channel, bitrate, host, port)
        self.interface = interface
        self.name = name
        self.sync_period = sync_period
        self.heartbeat_s = float(heartbeat_s)
        self.master_node_id = master_node_id
        self._heartbeat: Any = None  # canopen PeriodicMessageTask while open
        self.network = canopen.Network()
        # the notifier thread sees a stop request only between recv() calls: keep them short
        self.network.NOTIFIER_CYCLE = 0.05
        self._lock = threading.Lock()
        self._open = False

    def open(self) -> CanNetwork:
        """Connect the bus, start SYNC and the heartbeat (CommunicationTimeout if the bus
        cannot be opened)."""
        with self._lock:
            if self._open:
                return self
            try:
                if self.interface == "socketcand":
                    self._probe_server()
                    logging.getLogger("can.interfaces.socketcand.socketcand").addFilter(
                        _PARTIAL_READ_FILTER)  # adding the same filter twice is a no-op
                self.network.connect(**self.kwargs)
            except (can.CanError, OSError, ValueError) as exc:
                self._shutdown()
                where = self.kwargs.get("host") or self.kwargs.get("channel")
                raise CommunicationTimeout(
                    f"{self.name}: cannot open {self.interface} bus at {where}"
                    f"{':' + str(self.kwargs['port']) if 'port' in self.kwargs else ''}: {exc}",
                    self.name) from exc
            try:
                if self.sync_period > 0:
                    self.network.sync.start(self.sync_period)
                self.start_heartbeat()
            except (can.CanError, OSError, ValueError) as exc:
                self._shutdown()
                raise CommunicationTimeout(f"{self.name}: cannot start SYNC / heartbeat: {exc}",
                                           self.name) from exc
            self._open = True
            return self

    def start_heartbeat(self) -> None:
        """Start producing the heartbeat (no-op with ``heartbeat_s`` 0 or if running)."""
        if self.heartbeat_s > 0 and self._heartbeat is None:
            self._heartbeat = self.network.send_periodic(
                HEARTBEAT_COB_BASE + self.master_node_id, bytes([NMT_OPERATIONAL]),
                self.heartbeat_s)

    def stop_heartbeat(self) -> None:
        """Stop producing the heartbeat (the drives watching it then fault). Safe twice."""
        task, self._heartbeat = self._heartbeat, None
        if task is not None:
            with contextlib.suppress(can.CanError, OSError, RuntimeError):
                task.stop()

    def _probe_server(self) -> None:
        """python-can's socketcand client retries a refused connection for 10 s (and leaks
        its socket): check the server is there first."""
        with socket.create_connection((self.kwargs["host"], self.kwargs["port"]), timeout=2.0):
            pass

    def close(self) -> None:
        """Stop the heartbeat, SYNC and PDO tasks, stop the notifier thread and shut the bus.
        Safe twice."""
        with self._lock:
            self._open = False
            self._shutdown()

    def _shutdown(self) -> None:
        heartbeat = self._heartbeat
        self.stop_heartbeat()
        with contextlib.suppress(can.CanError, OSError, RuntimeError):
            self.network.sync.stop()
        # python-can's stop() only flags its send thread: one that is sending as the bus shuts
        # raises in that thread (a closed socketcand socket); let each finish its period first
        wait = max(self.sync_period, self.heartbeat_s) + 0.2
        for task in (heartbeat, getattr(self.network.sync, "_task", None)):
            thread = _send_thread(task)
            if thread is not None and thread is not threading.current_thread():
                thread.join(wait)
        try:
            self.network.disconnect()
        except (can.CanError, OSError, RuntimeError, ValueError) as exc:
            log.debug("%s: error while disconnecting: %s", self.name, exc)
        self.network.bus = None

    def __enter__(self) -> CanNetwork:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
