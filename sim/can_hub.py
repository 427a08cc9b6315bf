"""A socketcand-protocol server on 127.0.0.1 that puts each TCP client on the sim's CAN bus.

python-can's ``socketcand`` interface connects to it (``interface="socketcand", host=...,
port=..., channel="can0", tcp_tune=True``). Wire (ASCII, each message in angle brackets):

- server greets ``< hi >``; client ``< open CHANNEL >`` -> ``< ok >`` (``< error ... >`` for
  another channel); client ``< rawmode >`` -> ``< ok >``; from then on the client is a port
  of the :class:`sim.can_bus.CanHub`;
- client -> hub ``< send ID DLC B0 B1 ... >`` (hex; 3 id digits = standard, 8 = extended);
- hub -> client ``< frame ID SECONDS.USEC HEXDATA >``.

Sockets use ``TCP_NODELAY`` and each handshake reply is a separate write (the client reads
them one by one). One selector thread serves all sockets; frames to a client are written by
the thread that relays them.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading

import can

from sim.can_bus import CanHub

_log = logging.getLogger(__name__)
_MAX_MESSAGE = 512


def format_frame(msg: can.Message) -> bytes:
    """``< frame ID SEC.USEC DATA >`` for one message."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    ts = msg.timestamp
    sec = int(ts)
    usec = round((ts - sec) * 1e6)
    if usec >= 1_000_000:
        sec, usec = sec + 1, usec - 1_000_000
    return f"< frame {ident} {sec}.{usec:06d} {bytes(msg.data).hex().upper()} >".encode()


def parse_send(text: str) -> can.Message:
    """Parse the inside of ``< send ID DLC B0 ... >``; raises ValueError when malformed."""
    parts = text.split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {text!r}")
    ident_text = parts[1]
    ident = int(ident_text, 16)
    dlc = int(parts[2], 16)
    data = bytes(int(b, 16) for b in parts[3:])
    if not 0 <= dlc <= 8 or len(data) != dlc:
        raise ValueError(f"DLC {dlc} does not match {len(data)} data bytes")
    extended = len(ident_text) > 3
    if ident > (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"CAN id {ident_text} out of range")
    return can.Message(arbitration_id=ident, is_extended_id=extended, dlc=dlc, data=data)


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = b""
        self.stage = "open"  # open -> rawmode -> raw
        self.port: int | None = None
        self.write_lock = threading.Lock()
        self.alive = True

    def deliver(self, msg: can.Message) -> None:
        self.write(format_frame(msg))

    def write(self, data: bytes) -> None:
        if not self.alive:
            return
        with self.write_lock:
            try:
                self.sock.sendall(data)
            except OSError:
                self.alive = False


class SocketcandServer:
    """socketcand rawmode server for one channel of a :class:`CanHub`."""

    def __init__(self, hub: CanHub, host: str = "127.0.0.1", port: int = 0,
                 channel: str = "can0") -> None:
        self.hub = hub
        self.channel = channel
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(16)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._selector = selectors.DefaultSelector()
        self._clients: dict[int, _Client] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()

    def start(self) -> None:
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="socketcand-hub", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._selector.select(timeout=0.5):
                if key.data == "wake":
                    continue
                if key.data is None:
                    self._accept()
                else:
                    self._read(key.data)

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(2.0)
        client = _Client(sock)
        self._clients[sock.fileno()] = client
        self._selector.register(sock, selectors.EVENT_READ, client)
        client.write(b"< hi >")

    def _drop(self, client: _Client) -> None:
        client.alive = False
        if client.port is not None:
            self.hub.detach(client.port)
            client.port = None
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._selector.unregister(client.sock)
        self._clients.pop(client.sock.fileno(), None)
        with contextlib.suppress(OSError):
            client.sock.close()

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.buffer += data
        while True:
            start = client.buffer.find(b"<")
            end = client.buffer.find(b">", start + 1) if start >= 0 else -1
            if start < 0:
                client.buffer = b""
                return
            if end < 0:
                client.buffer = client.buffer[start:]
                if len(client.buffer) > _MAX_MESSAGE:
                    client.buffer = b""
                return
            text = client.buffer[start + 1:end].decode("ascii", "replace").strip()
            client.buffer = client.buffer[end + 1:]
            self._command(client, text)
            if not client.alive:
                self._drop(client)
                return

    def _command(self, client: _Client, text: str) -> None:
        words = text.split()
        if not words:
            return
        if client.stage == "open":
            if words[0] == "open" and len(words) == 2 and words[1] == self.channel:
                client.stage = "rawmode"
                client.write(b"< ok >")
            else:
                client.write(f"< error could not open bus {text!r} >".encode())
            return
        if client.stage == "rawmode":
            if words[0] == "rawmode":
                client.stage = "raw"
                client.write(b"< ok >")
                client.port = self.hub.attach(client.deliver)
            else:
                client.write(b"< error expected rawmode >")
            return
        if words[0] == "send":
            try:
                msg = parse_send(text)
            except ValueError as exc:
                client.write(f"< error {exc} >".encode())
                return
            if client.port is not None:
                self.hub.send(msg, client.port)
        elif words[0] == "echo":
            client.write(b"< echo >")
        else:
            client.write(b"< error unknown command >")

    def close(self) -> None:
        """Stop serving and close every socket. Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for client in list(self._clients.values()):
            self._drop(client)
        self._selector.close()
        for sock in (self._listener, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                sock.close()
