"""A Modbus link (one pymodbus sync client, TCP or RTU) shared by the drives on it.

Every request has a timeout and a bounded number of retries; a timed-out, broken or
wrong-length reply drops the connection and reconnects before the next try, so a late reply
is not taken for the answer to a later request. An exception reply is not retried: it becomes a
:class:`ModbusExceptionError` naming the register and the drive. Thread-safe.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException
from pymodbus.framer import FramerType

from drivers.errors import CommunicationTimeout, ModbusExceptionError, ProtocolError
from drivers.protocol.az_map import EXCEPTION_TEXT

log = logging.getLogger(__name__)


class SelectSerialClient(ModbusSerialClient):
    """pymodbus' sync serial client polls in steps of at least 1 ms and ends a reply only after
    a quiet step, so every RTU reply costs >= 2 ms. This one wakes on the first byte
    (``select``) and hands over what has arrived; pymodbus' RTU framer asks again until the
    frame (with its CRC) is complete."""

    def recv(self, size: int | None) -> bytes:
        sock = self.socket
        if sock is None or size is not None:
            return bytes(super().recv(size))
        try:
            fd = sock.fileno()
        except (AttributeError, OSError, ValueError):
            return bytes(super().recv(size))
        try:
            ready, _, _ = select.select([fd], [], [], self.comm_params.timeout_connect)
            if not ready:
                return b""
            return bytes(sock.read(sock.in_waiting or 1))
        except OSError:
            self.close()
            raise ConnectionException(str(self)) from None


class RegisterLink(Protocol):
    """Holding-register access the Modbus axis needs (a :class:`ModbusLink` or a test double).

    ``what`` names the register for error messages (e.g. ``"target_position@0x005C"``),
    ``part`` the drive (e.g. ``"x"``).
    """

    def read_registers(self, device_id: int, address: int, count: int, what: str,
                       part: str) -> list[int]: ...

    def write_registers(self, device_id: int, address: int, values: Sequence[int], what: str,
                        part: str) -> None: ...


class ModbusLink:
    """A pymodbus client with timeouts, ``retries`` extra tries per request, and reconnect.

    ``client_factory`` builds a fresh (unconnected) pymodbus sync client; ``name`` says where
    the link goes (for messages). Use :meth:`tcp` or :meth:`rtu` to build one.
    """

    def __init__(self, client_factory: Callable[[], Any], name: str, retries: int = 2,
                 retry_delay: float = 0.02, sleep: Callable[[float], None] = time.sleep) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.name = name
        self.retries = retries
        self.retry_delay = retry_delay
        self._factory = client_factory
        self._sleep = sleep
        self._client: Any = None
        self._lock = threading.Lock()
        self._closed = False
        self.connect_count = 0  # connections opened (first + reconnects)

    @classmethod
    def tcp(cls, host: str, port: int, timeout: float = 0.25, retries: int = 2) -> ModbusLink:
        """Modbus TCP to ``host:port``; ``timeout`` s per try."""
        return cls(lambda: ModbusTcpClient(host, port=port, timeout=timeout, retries=0),
                   f"modbus-tcp {host}:{port}", retries)

    @classmethod
    def rtu(cls, port: str, baudrate: int = 115200, parity: str = "N", stopbits: int = 1,
            timeout: float = 0.25, retries: int = 2) -> ModbusLink:
        """Modbus RTU on serial ``port``; ``timeout`` s per try."""
        return cls(lambda: SelectSerialClient(port, framer=FramerType.RTU, baudrate=baudrate,
                                              parity=parity, stopbits=stopbits, bytesize=8,
                                              timeout=timeout, retries=0),
                   f"modbus-rtu {port}", retries)

    def connect(self) -> None:
        """Open the link now (CommunicationTimeout if it cannot be opened)."""
        with self._lock:
            self._ensure_client("link")

    def read_registers(self, device_id: int, address: int, count: int, what: str,
                       part: str) -> list[int]:
        """Read ``count`` holding registers from ``address`` (function 3)."""
        response = self._execute(
            lambda c: c.read_holding_registers(address, count=count, device_id=device_id),
            what, part, expect=count)
        return list(response.registers)

    def write_registers(self, device_id: int, address: int, values: Sequence[int], what: str,
                        part: str) -> None:
        """Write holding registers from ``address`` (function 16)."""
        words = [int(v) & 0xFFFF for v in values]
        self._execute(lambda c: c.write_registers(address, words, device_id=device_id),
                      what, part)

    def close(self) -> None:
        """Close the client; later requests raise CommunicationTimeout. Safe to call twice."""
        with self._lock:
            self._closed = True
            self._drop()

    # --- internals ----------------------------------------------------------------------------
    def _execute(self, call: Callable[[Any], Any], what: str, part: str,
                 expect: int | None = None) -> Any:
        """Run ``call(client)`` with retries. ``expect``: the number of registers a read must
        return; another count (a late reply to an earlier, timed-out request, which RTU cannot
        tell apart by a transaction id) is retried like a lost reply."""
        last: Exception | None = None
        with self._lock:
            for attempt in range(self.retries + 1):
                if attempt:
                    self._sleep(self.retry_delay)
                try:
                    client = self._ensure_client(part)
                    response = call(client)
                except CommunicationTimeout as exc:
                    last = exc
                    continue
                except (ModbusException, OSError) as exc:
                    log.debug("%s: %s try %d failed: %s", self.name, what, attempt + 1, exc)
                    last = exc
                    self._drop()
                    continue
                if response.isError():
                    code = int(getattr(response, "exception_code", 0))
                    text = EXCEPTION_TEXT.get(code, f"exception {code}")
                    raise ModbusExceptionError(
                        f"drive {part}: Modbus exception {code} ({text}) on {what}",
                        part, what, code)
                got = len(getattr(response, "registers", []))
                if expect is not None and got != expect:
                    last = ProtocolError(f"drive {part}: reading {what} returned {got} "
                                         f"registers, expected {expect}", part)
                    self._drop()
                    continue
                return response
        if isinstance(last, ProtocolError):
            raise last
        raise CommunicationTimeout(
            f"drive {part}: no valid reply to {what} on {self.name} after "
            f"{self.retries + 1} tries ({last})", part) from last

    def _ensure_client(self, part: str) -> Any:
        if self._closed:
            raise CommunicationTimeout(f"{self.name} is closed", part)
        if self._client is None:
            client = self._factory()
            try:
                ok = client.connect()
            except (ModbusException, OSError) as exc:
                client.close()
                raise CommunicationTimeout(f"cannot open {self.name}: {exc}", part) from exc
            if not ok:
                client.close()
                raise CommunicationTimeout(f"cannot open {self.name}", part)
            self._client = client
            self.connect_count += 1
        return self._client

    def _drop(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            finally:
                self._client = None
