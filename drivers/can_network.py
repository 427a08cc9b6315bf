"""One CAN bus (python-can) and its canopen ``Network``, shared by every node on it.

The interface is config, not code: ``socketcand`` (TCP to a socketcand server such as the sim's
hub), ``slcan`` (a serial USB-CAN adapter, or the sim's emulated one on a pty), ``socketcan``
(kernel CAN on a real Linux machine, e.g. ``can0``) or ``virtual`` (in one process only).
This network produces SYNC every ``sync_period`` s when that is > 0 (the SYNC-driven TPDOs of
the drives depend on it); set 0 when another node is the SYNC producer. Every SYNC brings
TPDOs from every drive, all decoded in Python under the GIL: a shorter period gives fresher
status but costs CPU, and CPU-bound Python threads in the same process delay that decoding.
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


class CanNetwork:
    """A canopen ``Network`` on one python-can bus; ``network`` is usable after :meth:`open`."""

    def __init__(self, interface: str, channel: str, *, bitrate: int = 500_000,
                 host: str | None = None, port: int | None = None,
                 sync_period: float = 0.01, name: str = "can") -> None:
        self.kwargs = bus_kwargs(interface, channel, bitrate, host, port)
        self.interface = interface
        self.name = name
        self.sync_period = sync_period
        self.network = canopen.Network()
        # the notifier thread sees a stop request only between recv() calls: keep them short
        self.network.NOTIFIER_CYCLE = 0.05
        self._lock = threading.Lock()
        self._open = False

    def open(self) -> CanNetwork:
        """Connect the bus and start SYNC (CommunicationTimeout if the bus cannot be opened)."""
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
            if self.sync_period > 0:
                self.network.sync.start(self.sync_period)
            self._open = True
            return self

    def _probe_server(self) -> None:
        """python-can's socketcand client retries a refused connection for 10 s (and leaks
        its socket): check the server is there first."""
        with socket.create_connection((self.kwargs["host"], self.kwargs["port"]), timeout=2.0):
            pass

    def close(self) -> None:
        """Stop SYNC and PDO tasks, stop the notifier thread and shut the bus. Safe twice."""
        with self._lock:
            self._open = False
            self._shutdown()

    def _shutdown(self) -> None:
        with contextlib.suppress(can.CanError, OSError, RuntimeError):
            self.network.sync.stop()
        try:
            self.network.disconnect()
        except (can.CanError, OSError, RuntimeError, ValueError) as exc:
            log.debug("%s: error while disconnecting: %s", self.name, exc)
        self.network.bus = None

    def __enter__(self) -> CanNetwork:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
