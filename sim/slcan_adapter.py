"""An emulated SLCAN (Lawicel ASCII) USB-CAN adapter on a pseudo-terminal, on the sim's CAN bus.

Clients open :attr:`SlcanAdapter.path` with python-can ``interface="slcan",
sleep_after_open=0``. Commands end in ``\\r``; replies: ``\\r`` OK, ``\\a`` (BEL) error.

========  ==========================================  =====================================
command   meaning                                     reply
========  ==========================================  =====================================
``O``     open the channel                            ``\\r`` (``\\a`` if already open)
``L``     open listen-only (no transmit)              ``\\r``
``C``     close the channel                           ``\\r``
``Sn``    bitrate n = 0..8 (10k..1M), channel closed  ``\\r`` (``\\a`` while open)
``sXXYY`` BTR0/BTR1 bitrate, channel closed           ``\\r``
``V``     hardware/software version                   ``V1013\\r``
``N``     serial number                               ``NSIM0\\r``
``F``     status flags                                ``F00\\r``
``Zn``    timestamps off/on (ignored)                 ``\\r``
``tIIILDD..``  send standard frame (L = DLC)          ``z\\r`` (``\\a`` when closed / bad)
``TIIIIIIIILDD..`` send extended frame                ``Z\\r``
``rIIIL`` / ``RIIIIIIIIL``  remote frames             ``z\\r`` / ``Z\\r``
========  ==========================================  =====================================

Frames from the bus reach the client as ``tIIILDD..\\r`` / ``TIIIIIIIILDD..\\r`` while open,
through a queue of :data:`RX_QUEUE_FRAMES`: a client too slow to read loses frames (counted in
``frames_overrun``) instead of stalling the bus. Set to a bitrate other than the bus's
(``S6`` = 500 kbit/s by default) the adapter neither receives nor sends (``\\a``).
"""

from __future__ import annotations

import os
import queue
import threading

import can

from sim.can_bus import CanHub
from sim.pty_bridge import PtyEndpoint

OK = b"\r"
RX_QUEUE_FRAMES = 512  # frames buffered toward a slow client before the adapter drops some
ERROR = b"\a"
BITRATES = {
    "0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000,
    "5": 250_000, "6": 500_000, "7": 750_000, "8": 1_000_000,
}


def encode_frame(msg: can.Message) -> bytes:
    """A bus frame as the adapter delivers it (with the trailing ``\\r``)."""
    if msg.is_remote_frame:
        head = f"R{msg.arbitration_id:08X}" if msg.is_extended_id else \
            f"r{msg.arbitration_id:03X}"
        return f"{head}{msg.dlc:d}\r".encode()
    head = f"T{msg.arbitration_id:08X}" if msg.is_extended_id else f"t{msg.arbitration_id:03X}"
    return f"{head}{msg.dlc:d}{bytes(msg.data).hex().upper()}\r".encode()


def decode_frame(line: str) -> can.Message:
    """Parse a ``t``/``T``/``r``/``R`` command (without ``\\r``); ValueError if malformed."""
    kind = line[:1]
    id_len = 3 if kind in ("t", "r") else 8
    if kind not in ("t", "T", "r", "R") or len(line) < 1 + id_len + 1:
        raise ValueError(f"not a frame command: {line!r}")
    ident = int(line[1:1 + id_len], 16)
    dlc = int(line[1 + id_len], 16)
    if dlc > 8 or (id_len == 3 and ident > 0x7FF) or ident > 0x1FFFFFFF:
        raise ValueError(f"bad id or DLC in {line!r}")
    remote = kind in ("r", "R")
    payload = line[2 + id_len:]
    if remote:
        if payload:
            raise ValueError(f"remote frame with data: {line!r}")
        data = b""
    else:
        if len(payload) != 2 * dlc:
            raise ValueError(f"DLC {dlc} does not match data in {line!r}")
        data = bytes.fromhex(payload)
    return can.Message(arbitration_id=ident, is_extended_id=id_len == 8,
                       is_remote_frame=remote, dlc=dlc, data=data)


class SlcanAdapter:
    """The adapter: a pty for the client, a port on the hub for the bus."""

    def __init__(self, hub: CanHub, link_path: str | None = None,
                 baudrate: int | None = None) -> None:
        self.hub = hub
        self._pty = PtyEndpoint(link_path, baudrate)
        self._write_lock = threading.Lock()
        self._open = False
        self._listen_only = False
        self.bitrate = hub.bitrate
        self._outbox: queue.Queue[bytes] = queue.Queue(maxsize=RX_QUEUE_FRAMES)
        self.frames_overrun = 0
        self._pending = 0  # chunks queued or being written by the writer thread
        self._port = hub.attach(self._deliver)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: threading.Thread | None = None

    @property
    def path(self) -> str:
        """The pty a client opens."""
        return self._pty.path

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="slcan-adapter", daemon=True)
        self._thread.start()
        self._writer = threading.Thread(target=self._drain, name="slcan-writer", daemon=True)
        self._writer.start()

    def _write(self, data: bytes) -> None:
        """Send bytes to the client in order, never blocking the caller: written at once when
        nothing is queued and the pty takes it all, else queued for the writer thread."""
        with self._write_lock:
            if self._pending == 0 and self._pty.baudrate is None:
                try:
                    n = os.write(self._pty.master_fd, data)
                except BlockingIOError:
                    n = 0
                except OSError:
                    return  # closed
                data = data[n:]
                if not data:
                    return
            try:
                self._outbox.put_nowait(data)
                self._pending += 1
            except queue.Full:
                self.frames_overrun += 1

    def _deliver(self, msg: can.Message) -> None:
        """A bus frame for the client; with the queue full it is lost (adapter RX overrun),
        so a slow client never holds up the bus."""
        if self._open and self.bitrate == self.hub.bitrate:  # a wrong bitrate hears nothing
            self._write(encode_frame(msg))

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                first = self._outbox.get(timeout=0.1)
            except queue.Empty:
                continue
            chunks = [first]
            while len(chunks) < 64:
                try:
                    chunks.append(self._outbox.get_nowait())
                except queue.Empty:
                    break
            self._pty.write(b"".join(chunks))  # may wait for a slow client
            with self._write_lock:
                self._pending -= len(chunks)

    def _run(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            data = self._pty.read(0.1)
            if not data:
                continue
            buffer += data
            while b"\r" in buffer:
                line, _, buffer = buffer.partition(b"\r")
                self._write(self.command(line.decode("ascii", "replace").strip("\n")))
            if len(buffer) > 64:  # no command is that long: garbage
                buffer = b""
                self._write(ERROR)

    def command(self, line: str) -> bytes:
        """Execute one command line (without ``\\r``); returns the reply bytes."""
        if not line:
            return OK
        head = line[0]
        if head in ("t", "T", "r", "R"):
            if not self._open or self._listen_only or self.bitrate != self.hub.bitrate:
                return ERROR
            try:
                msg = decode_frame(line)
            except ValueError:
                return ERROR
            self.hub.send(msg, self._port)
            return b"Z\r" if head in ("T", "R") else b"z\r"
        if line in ("O", "L"):
            if self._open:
                return ERROR
            self._open, self._listen_only = True, line == "L"
            return OK
        if line == "C":
            self._open = False
            return OK
        if head == "S" and len(line) == 2:
            if self._open or line[1] not in BITRATES:
                return ERROR
            self.bitrate = BITRATES[line[1]]
            return OK
        if head == "s" and len(line) == 5:
            return ERROR if self._open else OK
        if line == "V":
            return b"V1013\r"
        if line == "v":
            return b"v0100\r"
        if line == "N":
            return b"NSIM0\r"
        if line == "F":
            return b"F00\r"
        if head == "Z" and line[1:] in ("0", "1"):
            return OK
        return ERROR

    def close(self) -> None:
        """Stop the adapter, leave the bus, close the pty. Safe to call twice."""
        self._stop.set()
        self.hub.detach(self._port)
        for thread in (self._thread, self._writer):
            if thread is not None:
                thread.join(timeout=2.0)
        self._pty.close()
