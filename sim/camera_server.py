"""Loopback TCP server of the two simulated cameras (protocol: :mod:`drivers.protocol.camera`).

Each trigger exposes the camera now (machine clock), renders the world over the exposure and
answers, no earlier than the exposure's end, with a header and the mono8 pixels. Faults from
the fault board: ``camera_black`` delivers an all-black frame, ``camera_missing`` a header with
status "no frame". A trigger for an unknown camera gets status "unknown camera"; bytes that are
not a trigger get status "bad request" and the connection is closed (the stream cannot be
re-synchronised). Any number of clients; each connection is served by its own thread.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading

import numpy as np

from drivers.protocol import camera as proto
from sim.world import World

log = logging.getLogger(__name__)

_POLL = 0.1  # s, real time: how often blocked threads look at the stop flag
_NAMES = {proto.CAMERA_TOP: "top", proto.CAMERA_BOTTOM: "bottom"}


class CameraServer:
    """Serves ``world``'s cameras on ``host``:``port`` (0 = an ephemeral port)."""

    def __init__(self, world: World, host: str = "127.0.0.1", port: int = 0) -> None:
        self._world = world
        self._host = host
        self._requested_port = port
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._clients: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._seq = {"top": 0, "bottom": 0}
        self.port = 0

    def start(self) -> None:
        """Bind, listen and start accepting clients."""
        if self._listener is not None:
            return
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self._host, self._requested_port))
        except OSError:
            listener.close()
            raise
        listener.listen(8)
        listener.settimeout(_POLL)
        self._listener = listener
        self.port = listener.getsockname()[1]
        thread = threading.Thread(target=self._accept, name="sim-camera-accept", daemon=True)
        self._threads.append(thread)
        thread.start()

    def close(self) -> None:
        """Stop serving, drop every client, join the threads. Safe to call twice."""
        self._stop.set()
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
        for thread in list(self._threads):
            thread.join(timeout=5.0)
        self._threads.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def _accept(self) -> None:
        listener = self._listener
        while listener is not None and not self._stop.is_set():
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client.settimeout(_POLL)
            with self._lock:
                self._clients.add(client)
            thread = threading.Thread(target=self._serve, args=(client,),
                                      name="sim-camera-client", daemon=True)
            self._threads = [t for t in self._threads if t.is_alive()]
            self._threads.append(thread)
            thread.start()

    def _serve(self, client: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                data = self._receive(client, proto.TRIGGER_SIZE)
                if data is None:
                    return
                try:
                    trigger = proto.Trigger.decode(data)
                except proto.CameraFrameError:
                    req_id = int.from_bytes(data[8:12], "little")
                    client.sendall(_header(proto.STATUS_BAD_REQUEST, req_id).encode())
                    self._hang_up(client)
                    return
                client.sendall(self.respond(trigger))
        except OSError:
            return
        finally:
            with self._lock:
                self._clients.discard(client)
            client.close()

    def _hang_up(self, client: socket.socket) -> None:
        """Close our side, then discard what the client still sends (so no reset loses the
        reply), for at most ~0.5 s."""
        client.shutdown(socket.SHUT_WR)
        for _ in range(5):
            try:
                if not client.recv(4096):
                    return
            except TimeoutError:
                continue

    def _receive(self, client: socket.socket, size: int) -> bytes | None:
        data = b""
        while len(data) < size:
            if self._stop.is_set():
                return None
            try:
                chunk = client.recv(size - len(data))
            except TimeoutError:
                continue
            if not chunk:
                return None
            data += chunk
        return data

    def respond(self, trigger: proto.Trigger) -> bytes:
        """The full reply (header and pixels) to one trigger."""
        name = _NAMES.get(trigger.camera)
        if name is None:
            return _header(proto.STATUS_UNKNOWN_CAMERA, trigger.req_id).encode()
        world = self._world
        fault = world.faults.take_camera_fault(name)
        if fault == "missing":
            return _header(proto.STATUS_NO_FRAME, trigger.req_id).encode()
        image, meta = world.grab(name)
        if fault == "black":
            image = np.zeros_like(image)
        remaining = meta["timestamp"] + meta["exposure"] - world.clock.now()
        if remaining > 0:  # a frame cannot arrive before its exposure ends
            world.clock.sleep(remaining)
        with self._lock:
            self._seq[name] += 1
            seq = self._seq[name]
        height, width = image.shape
        header = proto.FrameHeader(proto.STATUS_OK, trigger.req_id, seq, width, height,
                                   float(meta["timestamp"]), float(meta["exposure"]),
                                   proto.FLAG_MOTION_BLUR if meta["moving"] else 0)
        return header.encode() + np.ascontiguousarray(image, dtype=np.uint8).tobytes()


def _header(status: int, req_id: int) -> proto.FrameHeader:
    return proto.FrameHeader(status, req_id, 0, 0, 0, 0.0, 0.0)
