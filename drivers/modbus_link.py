"""A Modbus link (one pymodbus sync client, TCP or RTU) shared by the drives on it.

Every request has a timeout and a bounded number of retries; a timed-out, broken or
wrong-length reply drops the connection and reconnects before the next try, so a late reply
is not taken for the answer to a later request. An exception reply is not retried: it becomes a
:class:`ModbusExceptionError` naming the register and the drive.

Thread-safe: one request is on the wire at a time, and the link is held for one try, not for a
whole retry loop. An ``urgent`` write (a stop) goes before every ordinary request still waiting,
so it waits at most for the one request in flight. :class:`KeepAlive` keeps the drives on a
link inside their communication timeout while the link is otherwise idle.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Protocol

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException
from pymodbus.framer import FramerType

from drivers.errors import (
    CommunicationTimeout,
    DriverError,
    ModbusExceptionError,
    MotionCancelled,
    ProtocolError,
)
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
    ``part`` the drive (e.g. ``"x"``); an ``urgent`` write (a stop) goes before waiting requests.
    """

    def read_registers(self, device_id: int, address: int, count: int, what: str,
                       part: str, *, single_try: bool = False) -> list[int]: ...

    def write_registers(self, device_id: int, address: int, values: Sequence[int], what: str,
                        part: str, *, urgent: bool = False,
                        skip_if: Callable[[], bool] | None = None) -> None: ...


class RequestGate:
    """One request at a time on a link (or a serial port), first come first served; urgent
    requests (stops) go before every ordinary one waiting. A retry queues up again behind the
    requests that arrived meanwhile, so nobody waits for another's whole retry loop.

    :meth:`turn` waits at most ``busy_timeout`` s (then CommunicationTimeout): the request in
    flight is bounded by its own timeout, so this only trips if a transport hangs.
    """

    def __init__(self, name: str, busy_timeout: float = 5.0) -> None:
        self.name = name
        self.busy_timeout = busy_timeout
        self._cond = threading.Condition()
        self._busy = False
        self._queues: tuple[deque[object], deque[object]] = (deque(), deque())  # urgent, other

    @property
    def waiting(self) -> int:
        """Requests waiting for the link now (diagnostics and tests)."""
        return len(self._queues[0]) + len(self._queues[1])

    def _my_turn(self, ticket: object) -> bool:
        if self._busy:
            return False
        urgent, ordinary = self._queues
        head = urgent[0] if urgent else (ordinary[0] if ordinary else None)
        return head is ticket

    @contextmanager
    def turn(self, part: str, urgent: bool = False) -> Iterator[None]:
        """Hold the link for one request (``urgent``: ahead of every ordinary waiter)."""
        ticket = object()
        queue = self._queues[0 if urgent else 1]
        with self._cond:
            queue.append(ticket)
            try:
                free = self._cond.wait_for(lambda: self._my_turn(ticket), self.busy_timeout)
            finally:
                queue.remove(ticket)
                self._cond.notify_all()  # the next in line may be free now
            if not free:
                raise CommunicationTimeout(f"{part}: {self.name} stayed busy for "
                                           f"{self.busy_timeout} s", part)
            self._busy = True
        try:
            yield
        finally:
            with self._cond:
                self._busy = False
                self._cond.notify_all()


class ModbusLink:
    """A pymodbus client with timeouts, ``retries`` extra tries per request, and reconnect.

    ``client_factory`` builds a fresh (unconnected) pymodbus sync client; ``name`` says where
    the link goes (for messages). Use :meth:`tcp` or :meth:`rtu` to build one.
    """

    def __init__(self, client_factory: Callable[[], Any], name: str, retries: int = 2,
                 retry_delay: float = 0.02, sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.name = name
        self.retries = retries
        self.retry_delay = retry_delay
        self._factory = client_factory
        self._sleep = sleep
        self._clock = clock
        self._client: Any = None
        self._gate = RequestGate(name)
        self._closed = False
        self._last_reply: dict[int, float] = {}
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
        with self._gate.turn("link", urgent=True):
            self._ensure_client("link")

    def read_registers(self, device_id: int, address: int, count: int, what: str,
                       part: str, *, single_try: bool = False) -> list[int]:
        """Read ``count`` holding registers from ``address`` (function 3); ``single_try``:
        no retries (a keep-alive must not hold its thread in one drive's retry loop)."""
        response = self._execute(
            lambda c: c.read_holding_registers(address, count=count, device_id=device_id),
            device_id, what, part, expect=count, tries=1 if single_try else None)
        return list(response.registers)

    def write_registers(self, device_id: int, address: int, values: Sequence[int], what: str,
                        part: str, *, urgent: bool = False,
                        skip_if: Callable[[], bool] | None = None) -> None:
        """Write holding registers from ``address`` (function 16). ``urgent`` (a stop): before
        every ordinary request waiting for the link. ``skip_if``: checked once the link is
        ours, before each try; if true nothing is sent and MotionCancelled is raised (a move
        overtaken by a stop from another thread)."""
        words = [int(v) & 0xFFFF for v in values]
        self._execute(lambda c: c.write_registers(address, words, device_id=device_id),
                      device_id, what, part, urgent=urgent, skip_if=skip_if)

    def idle_for(self, device_id: int) -> float:
        """Seconds since ``device_id`` last answered a request (inf if it never did)."""
        last = self._last_reply.get(device_id)
        return float("inf") if last is None else self._clock() - last

    def close(self) -> None:
        """Close the client; later requests raise CommunicationTimeout. Safe to call twice."""
        self._closed = True  # a retry loop in another thread gives up at its next try
        with self._gate.turn("link", urgent=True):
            self._drop()

    # --- internals ----------------------------------------------------------------------------
    def _execute(self, call: Callable[[Any], Any], device_id: int, what: str, part: str,
                 expect: int | None = None, urgent: bool = False,
                 skip_if: Callable[[], bool] | None = None, tries: int | None = None) -> Any:
        """Run ``call(client)`` with retries (``tries`` in all, default retries + 1), holding
        the link for one try at a time.
        ``expect``: the number of registers a read must return; another count (a late reply
        to an earlier, timed-out request, which RTU cannot tell apart by a transaction id) is
        retried like a lost reply."""
        last: Exception | None = None
        tries = self.retries + 1 if tries is None else tries
        for attempt in range(tries):
            if attempt:
                self._sleep(self.retry_delay)
            with self._gate.turn(part, urgent):
                if skip_if is not None and skip_if():
                    raise MotionCancelled(part, f"drive {part}: {what} overtaken by a stop; "
                                                "not sent")
                try:
                    client = self._ensure_client(part)
                    response = call(client)
                except CommunicationTimeout as exc:
                    last = exc
                    if self._closed:
                        break
                    continue
                except (ModbusException, OSError) as exc:
                    log.debug("%s: %s try %d failed: %s", self.name, what, attempt + 1, exc)
                    last = exc
                    self._drop()
                    continue
                self._last_reply[device_id] = self._clock()  # even an exception reply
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
            f"{tries} tries ({last})", part) from last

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


class KeepAlive:
    """Keeps the drives of one link inside their communication timeout (AZ-style watchdog).

    Each drive is added with the longest ``interval`` (s) it may go without a request and a
    ``probe`` (e.g. a single-try status read, so a silent drive holds the thread for one
    timeout only). A daemon thread runs every probe whose drive has had no answered request
    for ``interval`` s; requests the controller makes anyway count, so a busy
    link costs nothing extra. Probes are ordinary requests: a stop (urgent) goes before them.
    A failing probe is logged, not raised (the controller's own requests report the error).
    """

    def __init__(self, link: ModbusLink, clock: Callable[[], float] = time.monotonic) -> None:
        self.link = link
        self._clock = clock
        self._drives: list[tuple[int, float, Callable[[], object], str]] = []
        self._failing: set[int] = set()
        self._probed: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def add(self, device_id: int, interval: float, probe: Callable[[], object],
            part: str) -> None:
        """Probe ``device_id`` (drive ``part``) whenever it has been idle ``interval`` s."""
        if not interval > 0:
            raise ValueError(f"drive {part}: keep-alive interval must be > 0 s, got {interval}")
        with self._lock:
            self._drives.append((device_id, interval, probe, part))

    def run_due(self) -> float:
        """Probe every drive that is due; returns the seconds until the next one is due.

        A drive counts as idle since its last answered request or its last probe, whichever
        is later, so a drive that does not answer is probed once per ``interval``, not in a
        tight loop."""
        with self._lock:
            drives = list(self._drives)
        wait = 1.0
        for device_id, interval, probe, part in drives:
            if self._stop.is_set():
                break
            if self._idle(device_id) >= interval:
                self._probed[device_id] = self._clock()
                try:
                    probe()
                except DriverError as exc:
                    if device_id not in self._failing:
                        log.warning("%s: keep-alive of drive %s failed: %s", self.link.name,
                                    part, exc)
                    self._failing.add(device_id)
                else:
                    self._failing.discard(device_id)
            wait = min(wait, interval - min(self._idle(device_id), interval))
        return max(wait, 0.001)

    def _idle(self, device_id: int) -> float:
        probed = self._probed.get(device_id)
        since_probe = float("inf") if probed is None else self._clock() - probed
        return min(self.link.idle_for(device_id), since_probe)

    def start(self) -> KeepAlive:
        """Start the daemon thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, daemon=True,
                                            name=f"keepalive {self.link.name}")
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self._stop.wait(self.run_due())

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread (waits at most ``timeout`` s for a probe in flight). Safe twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
