"""Test doubles for the driver unit tests: a loopback TCP peer base, a recording Modbus TCP
peer, a recording register link, an in-memory axis and a scripted serial port.
None of them uses the code under test."""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
from collections.abc import Callable, Iterator, Sequence

from drivers.axis import Axis, DriveState
from drivers.errors import MotionCancelled


class LoopbackPeer:
    """A TCP server on 127.0.0.1 that feeds each connection's bytes to :meth:`_consume`.

    Subclasses parse what they can from the buffer, answer on ``conn`` and return the unparsed
    rest. Every socket call has a 50 ms timeout, so :meth:`close` never hangs."""

    thread_name = "loopback-peer"

    def __init__(self) -> None:
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.05)
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()

    def _consume(self, buf: bytes, conn: socket.socket) -> bytes:
        raise NotImplementedError

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(0.05)
            self._conns.append(conn)
            buf = b""
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                buf = self._consume(buf + data, conn)

    def drop_connections(self) -> None:
        """Close every accepted connection (a dropped link, seen by the client)."""
        for conn in self._conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for conn in self._conns:
            conn.close()
        self._server.close()


class RecordingModbusPeer(LoopbackPeer):
    """A Modbus TCP server on 127.0.0.1 that records each request frame (raw bytes) and
    answers from ``answer(frame) -> reply PDU bytes or None (stay silent)``."""

    thread_name = "modbus-peer"

    def __init__(self, answer: Callable[[bytes], bytes | None]) -> None:
        self.answer = answer
        self.frames: list[bytes] = []
        super().__init__()

    def _consume(self, buf: bytes, conn: socket.socket) -> bytes:
        while len(buf) >= 7:
            length = struct.unpack(">H", buf[4:6])[0]
            if len(buf) < 6 + length:
                break
            frame, buf = buf[: 6 + length], buf[6 + length:]
            self.frames.append(frame)
            pdu = self.answer(frame)
            if pdu is not None:
                reply = frame[:4] + struct.pack(">H", len(pdu) + 1) + frame[6:7] + pdu
                conn.sendall(reply)
        return buf


def standard_answer(registers: dict[int, int]) -> Callable[[bytes], bytes | None]:
    """Answers FC3 from ``registers`` (address -> word, 0 if absent) and acknowledges FC16."""

    def answer(frame: bytes) -> bytes | None:
        fc = frame[7]
        address, count = struct.unpack(">HH", frame[8:12])
        if fc == 3:
            words = [registers.get(address + i, 0) for i in range(count)]
            return bytes([3, 2 * count]) + b"".join(struct.pack(">H", w) for w in words)
        if fc == 16:
            return bytes([16]) + frame[8:12]
        return bytes([fc | 0x80, 1])

    return answer


class RecordingLink:
    """A RegisterLink over a plain word image per device; records every request."""

    def __init__(self) -> None:
        self.words: dict[int, dict[int, int]] = {}
        self.requests: list[tuple[str, int, int, tuple[int, ...]]] = []
        self.urgent: list[tuple[int, int, tuple[int, ...]]] = []  # writes sent as urgent

    def set32(self, device_id: int, address: int, value: int) -> None:
        raw = value & 0xFFFFFFFF
        image = self.words.setdefault(device_id, {})
        image[address], image[address + 1] = raw >> 16, raw & 0xFFFF

    def read_registers(self, device_id: int, address: int, count: int, what: str,
                       part: str, *, single_try: bool = False) -> list[int]:
        self.requests.append(("read", device_id, address, (count,)))
        image = self.words.get(device_id, {})
        return [image.get(address + i, 0) for i in range(count)]

    def write_registers(self, device_id: int, address: int, values: Sequence[int], what: str,
                        part: str, *, urgent: bool = False,
                        skip_if: Callable[[], bool] | None = None) -> None:
        if skip_if is not None and skip_if():
            raise MotionCancelled(part)
        self.requests.append(("write", device_id, address, tuple(values)))
        if urgent:
            self.urgent.append((device_id, address, tuple(values)))
        image = self.words.setdefault(device_id, {})
        for i, v in enumerate(values):
            image[address + i] = v

    def requests_to(self, device_id: int) -> list[tuple[str, int, int, tuple[int, ...]]]:
        return [r for r in self.requests if r[1] == device_id]


class MemoryAxis(Axis):
    """An axis whose moves complete at once; records every hook call in ``calls``."""

    def __init__(self, name: str, unit: str = "mm", scale: float = 1000.0,
                 homed: bool = True, position: float = 0.0) -> None:
        super().__init__(name, unit, scale, default_velocity=10.0, default_accel=100.0)
        self.calls: list[tuple[str, tuple[int, ...]]] = []
        self.counts = round(position * scale)
        self.homed = homed
        self.moving = False
        self.alarm = 0

    def _enable(self) -> None:
        self.calls.append(("enable", ()))

    def _disable(self) -> None:
        self.calls.append(("disable", ()))

    def _start_homing(self) -> None:
        self.calls.append(("home", ()))
        self.counts, self.homed = 0, True

    def _start_move(self, target: int, velocity: int, accel: int) -> None:
        self.calls.append(("move", (target, velocity, accel)))
        self.counts = target

    def _stop(self) -> None:
        self.calls.append(("stop", ()))

    def _reset_alarm(self) -> None:
        self.calls.append(("reset", ()))
        self.alarm = 0

    def _read_state(self) -> DriveState:
        return DriveState(True, self.homed, self.moving, not self.moving, self.alarm,
                          "test alarm" if self.alarm else "", self.counts)


class ScriptedSerial:
    """A serial port double: each write pops the next scripted reply (bytes, or None for
    silence); records what was written."""

    def __init__(self, replies: Sequence[bytes | Callable[[bytes], bytes] | None]) -> None:
        self.replies = list(replies)
        self.written: list[bytes] = []
        self._pending = b""
        self.closed = False

    def write(self, data: bytes) -> int:
        self.written.append(data)
        reply = self.replies.pop(0) if self.replies else None
        if callable(reply):
            reply = reply(data)
        self._pending += reply or b""
        return len(data)

    def readline(self) -> bytes:
        line, sep, rest = self._pending.partition(b"\n")
        if not sep:
            self._pending = b""
            return line
        self._pending = rest
        return line + sep

    def reset_input_buffer(self) -> None:
        self._pending = b""

    def close(self) -> None:
        self.closed = True


@contextlib.contextmanager
def peer(answer: Callable[[bytes], bytes | None]) -> Iterator[RecordingModbusPeer]:
    server = RecordingModbusPeer(answer)
    try:
        yield server
    finally:
        server.close()
