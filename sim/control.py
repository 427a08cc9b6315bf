"""Loopback control endpoint of the sim: one JSON object per line, each way (TCP).

Requests and replies:

- ``{"cmd": "fault", "kind": K, ...}`` -> ``{"ok": true, "entry": {"t", "kind", "detail"}}``
  (kinds and keys: ``sim/faults.py``);
- ``{"cmd": "status"}`` -> ``{"ok": true, "t": machine_s, "faults": {...}, "axes": {...},
  "fault_log": [...]}``;
- ``{"cmd": "time"}`` -> ``{"ok": true, "t": machine_s}``;
- ``{"cmd": "motion_log"}`` with optional ``"axis": "x"`` and ``"since": machine_s`` ->
  ``{"ok": true, "time": machine_s, "axes": {"x": [...], ...}}`` (events:
  ``sim/motion_log.py``; machine time);
- ``{"cmd": "shutdown"}`` -> ``{"ok": true}``, then the sim exits;
- anything else (bad JSON, unknown command, bad fault keys) ->
  ``{"ok": false, "error": "..."}``. A line longer than 64 KiB is refused and the connection
  closed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import selectors
import socket
import threading
from collections.abc import Callable
from typing import Any

from sim.faults import FaultBoard, FaultCommandError

_log = logging.getLogger(__name__)
_MAX_LINE = 65536
_KNOWN = "fault, status, time, motion_log, shutdown"

MotionLogSource = Callable[[str | None, float | None], dict[str, list[dict[str, Any]]]]
"""``(axis or None, since or None) -> {axis: events}``; raises ValueError for an unknown axis."""


class ControlServer:
    """Serves the control protocol; ``status()`` supplies the axes part of a status reply."""

    def __init__(
        self,
        faults: FaultBoard,
        status: Callable[[], dict[str, Any]],
        on_shutdown: Callable[[], None],
        host: str = "127.0.0.1",
        port: int = 0,
        motion_log: MotionLogSource | None = None,
    ) -> None:
        self.faults = faults
        self._status = status
        self._motion_log = motion_log
        self._on_shutdown = on_shutdown
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(8)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._selector = selectors.DefaultSelector()
        self._buffers: dict[socket.socket, bytes] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()

    def start(self) -> None:
        self._selector.register(self._listener, selectors.EVENT_READ, "accept")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="sim-control", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._selector.select(timeout=0.5):
                if key.data == "wake":
                    continue
                if key.data == "accept":
                    with contextlib.suppress(OSError):
                        sock, _ = self._listener.accept()
                        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        sock.settimeout(2.0)
                        self._buffers[sock] = b""
                        self._selector.register(sock, selectors.EVENT_READ, "client")
                    continue
                client = key.fileobj
                if isinstance(client, socket.socket):
                    self._read(client)

    def _drop(self, sock: socket.socket) -> None:
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._selector.unregister(sock)
        self._buffers.pop(sock, None)
        with contextlib.suppress(OSError):
            sock.close()

    def _read(self, sock: socket.socket) -> None:
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return
        buffer = self._buffers.get(sock, b"") + data
        while b"\n" in buffer:
            line, _, buffer = buffer.partition(b"\n")
            if not line.strip():
                continue
            reply, shutdown = self.handle_line(line)
            try:
                sock.sendall(json.dumps(reply).encode() + b"\n")
            except OSError:
                self._drop(sock)
                return
            if shutdown:
                self._on_shutdown()
        if len(buffer) > _MAX_LINE:
            with contextlib.suppress(OSError):
                sock.sendall(b'{"ok": false, "error": "line too long"}\n')
            self._drop(sock)
            return
        self._buffers[sock] = buffer

    def handle_line(self, line: bytes) -> tuple[dict[str, Any], bool]:
        """Reply to one request line; the flag says whether to shut down afterwards."""
        try:
            request = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return {"ok": False, "error": f"not JSON: {exc}"}, False
        if not isinstance(request, dict):
            return {"ok": False, "error": "a request must be a JSON object"}, False
        cmd = request.get("cmd")
        if cmd == "fault":
            body = {k: v for k, v in request.items() if k != "cmd"}
            try:
                entry = self.faults.apply(body)
            except FaultCommandError as exc:
                return {"ok": False, "error": str(exc)}, False
            return {"ok": True, "entry": entry}, False
        if cmd == "status":
            return {
                "ok": True,
                "t": self.faults.clock(),
                "faults": self.faults.snapshot(),
                "fault_log": list(self.faults.log),
                "axes": self._status(),
            }, False
        if cmd == "time":
            return {"ok": True, "t": self.faults.clock()}, False
        if cmd == "motion_log":
            return self._motion_log_reply(request), False
        if cmd == "shutdown":
            return {"ok": True}, True
        return {"ok": False, "error": f"unknown cmd {cmd!r}; known: {_KNOWN}"}, False

    def _motion_log_reply(self, request: dict[str, Any]) -> dict[str, Any]:
        if self._motion_log is None:
            return {"ok": False, "error": "motion_log: this sim keeps no motion log"}
        unknown = sorted(set(request) - {"cmd", "axis", "since"})
        if unknown:
            return {"ok": False, "error": f"motion_log: unknown key(s) {', '.join(unknown)}; "
                                          "known: axis, since"}
        axis = request.get("axis")
        if axis is not None and not isinstance(axis, str):
            return {"ok": False, "error": f"motion_log.axis must be a string, got "
                                          f"{type(axis).__name__}"}
        since = request.get("since")
        if since is not None and (isinstance(since, bool) or not isinstance(since, int | float)
                                  or not math.isfinite(since)):
            return {"ok": False, "error": f"motion_log.since must be a finite number "
                                          f"(machine s), got {since!r}"}
        t = self.faults.clock()
        try:
            axes = self._motion_log(axis, None if since is None else float(since))
        except ValueError as exc:
            return {"ok": False, "error": f"motion_log: {exc}"}
        return {"ok": True, "time": t, "axes": axes}

    def close(self) -> None:
        """Stop serving and close every socket. Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        for sock in list(self._buffers):
            self._drop(sock)
        self._selector.close()
        for s in (self._listener, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                s.close()
