"""Cameras: one interface, ``grab() -> Frame``, three backends.

- :class:`SimCamera`: the sim's software-triggered TCP camera protocol
  (:mod:`drivers.protocol.camera`); reconnects on the next grab after any error.
- :class:`OpenCVCamera`: ``cv2.VideoCapture`` on a USB/UVC device index or a stream URL.
- :class:`FolderCamera`: replays the image files of a folder in name order.

Every backend's ``grab`` returns a frame exposed after the call (never one a driver buffered
before it), so a frame taken after a move shows the stage where the move ended.
``Frame.timestamp`` is host ``time.monotonic()`` when the grab was triggered; a backend that
knows the device's exposure time puts it in ``device_timestamp`` (device clock, s).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import CameraError, CameraTimeout
from drivers.protocol.camera import (
    CAMERA_IDS,
    FLAG_MOTION_BLUR,
    HEADER_SIZE,
    STATUS_OK,
    STATUS_TEXT,
    CameraFrameError,
    FrameHeader,
    Trigger,
)

IMAGE_SUFFIXES = (".png", ".pgm", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Frame:
    """One mono8 image (2-D uint8, row-major, top row first) with when and which it was."""

    image: np.ndarray
    timestamp: float
    seq: int
    device_timestamp: float | None = None
    motion_blur: bool = False


class Camera(ABC):
    """A camera named ``name``. ``grab`` returns the next frame or raises CameraError."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._closed = False

    def grab(self, timeout: float = 2.0) -> Frame:
        """Trigger (if the backend can) and return one frame within ``timeout`` s; the frame
        is exposed after this call (see each backend's ``_grab``)."""
        if not timeout > 0:
            raise ValueError(f"camera {self.name}: timeout must be > 0, got {timeout}")
        with self._lock:
            if self._closed:
                raise CameraError(f"camera {self.name} is closed", self.name)
            return self._grab(timeout)

    def close(self) -> None:
        """Release the device. Safe to call twice."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._close()

    @abstractmethod
    def _grab(self, timeout: float) -> Frame: ...

    @abstractmethod
    def _close(self) -> None: ...

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimCamera(Camera):
    """The simulated ``camera`` ("top" | "bottom") at ``host:port``; connects at once."""

    def __init__(self, host: str, port: int, camera: str = "top", *, name: str | None = None,
                 connect_timeout: float = 2.0) -> None:
        if camera not in CAMERA_IDS:
            raise ValueError(f"camera must be one of {sorted(CAMERA_IDS)}, got {camera!r}")
        super().__init__(name or camera)
        self.host, self.port, self.camera = host, port, camera
        self.connect_timeout = connect_timeout
        self._sock: socket.socket | None = None
        self._req_id = 0
        self._connect(connect_timeout)

    def _connect(self, timeout: float) -> socket.socket:
        if self._sock is None:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=timeout)
            except TimeoutError as exc:
                raise CameraTimeout(f"camera {self.name}: connecting to {self.host}:{self.port}"
                                    f" timed out", self.name) from exc
            except OSError as exc:
                raise CameraError(f"camera {self.name}: cannot connect to {self.host}:"
                                  f"{self.port}: {exc}", self.name) from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
        return self._sock

    def _grab(self, timeout: float) -> Frame:
        """Software trigger, then the frame the sim exposes for it: exposed after the call."""
        deadline = time.monotonic() + timeout
        sock = self._connect(timeout)
        self._req_id = (self._req_id + 1) & 0xFFFFFFFF
        started = time.monotonic()
        try:
            sock.sendall(Trigger(CAMERA_IDS[self.camera], self._req_id).encode())
            header = FrameHeader.decode(self._recv_exact(sock, HEADER_SIZE, deadline))
            pixels = self._recv_exact(sock, header.payload_size, deadline)
        except TimeoutError as exc:
            self._drop()
            raise CameraTimeout(f"camera {self.name}: no frame within {timeout} s",
                                self.name) from exc
        except (OSError, CameraFrameError) as exc:
            self._drop()
            raise CameraError(f"camera {self.name}: bad frame reply: {exc}", self.name) from exc
        if header.req_id != self._req_id:
            self._drop()
            raise CameraError(f"camera {self.name}: reply to trigger {header.req_id}, expected "
                              f"{self._req_id}", self.name)
        if header.status != STATUS_OK:
            raise CameraError(f"camera {self.name}: {STATUS_TEXT[header.status]}", self.name)
        image = np.frombuffer(pixels, dtype=np.uint8).reshape(header.height, header.width)
        return Frame(image, started, header.seq, header.timestamp,
                     bool(header.flags & FLAG_MOTION_BLUR))

    @staticmethod
    def _recv_exact(sock: socket.socket, size: int, deadline: float) -> bytes:
        buf = bytearray(size)
        view = memoryview(buf)
        got = 0
        while got < size:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("frame transfer timed out")
            sock.settimeout(remaining)
            n = sock.recv_into(view[got:])
            if n == 0:
                raise ConnectionError("camera server closed the connection")
            got += n
        return bytes(buf)

    def _drop(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _close(self) -> None:
        self._drop()


class OpenCVCamera(Camera):
    """A USB/UVC camera (device index) or stream (URL) through ``cv2.VideoCapture``.

    A live camera keeps exposing while nobody asks, and the capture driver buffers those
    frames: a plain ``read()`` may return one exposed before the request (before the move
    that preceded it ended). So the capture's buffer is set to one frame
    (``CAP_PROP_BUFFERSIZE``, where the backend supports it) and each grab first grabs and
    discards ``buffered_frames`` frames: by default 1 when the buffer size was accepted,
    else :data:`DEFAULT_DRIVER_BUFFERS` (V4L2's default buffer count); 0 for a video file,
    which has no exposure time (every frame is replayed in order).
    """

    DEFAULT_DRIVER_BUFFERS = 4

    def __init__(self, source: int | str, *, name: str = "camera", width: int | None = None,
                 height: int | None = None, open_timeout: float = 5.0,
                 buffered_frames: int | None = None) -> None:
        import cv2

        super().__init__(name)
        if buffered_frames is not None and buffered_frames < 0:
            raise ValueError(f"camera {name}: buffered_frames must be >= 0, got "
                             f"{buffered_frames}")
        self.source = source
        self._cap = self._open_capture(source, open_timeout)
        if not self._cap.isOpened():
            self._cap.release()
            raise CameraError(f"camera {name}: cannot open video source {source!r}", name)
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        is_file = self._cap.get(cv2.CAP_PROP_FRAME_COUNT) > 0
        self.buffer_size_set = not is_file and bool(self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1))
        if buffered_frames is None:
            buffered_frames = 0 if is_file else (
                1 if self.buffer_size_set else self.DEFAULT_DRIVER_BUFFERS)
        self.buffered_frames = buffered_frames
        self._seq = 0

    @staticmethod
    def _open_capture(source: int | str, open_timeout: float) -> Any:
        """The opened (or not) ``cv2.VideoCapture``; a test may substitute its own."""
        import cv2

        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(open_timeout * 1000)]
        return cv2.VideoCapture(source, cv2.CAP_ANY, params)

    def _grab(self, timeout: float) -> Frame:
        """Discard the ``buffered_frames`` frames the driver holds, then read the next one:
        exposed after the call (a video file: its next frame)."""
        import cv2

        self._cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(timeout * 1000))
        started = time.monotonic()
        for _ in range(self.buffered_frames):
            if not self._cap.grab():
                raise CameraError(f"camera {self.name}: no frame from {self.source!r}",
                                  self.name)
        ok, image = self._cap.read()
        if not ok or image is None:
            raise CameraError(f"camera {self.name}: no frame from {self.source!r}", self.name)
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        self._seq += 1
        return Frame(np.ascontiguousarray(image, dtype=np.uint8), started, self._seq)

    def _close(self) -> None:
        self._cap.release()


class FolderCamera(Camera):
    """Replays the images of folder ``path`` in file-name order; ``loop`` starts over at the
    end, else a grab past the last image raises CameraError."""

    def __init__(self, path: str | Path, loop: bool = False, *, name: str = "folder") -> None:
        super().__init__(name)
        self.path = Path(path)
        if not self.path.is_dir():
            raise CameraError(f"camera {name}: {self.path} is not a folder", name)
        self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise CameraError(f"camera {name}: no image files in {self.path}", name)
        self.loop = loop
        self._next = 0
        self._seq = 0

    def _grab(self, timeout: float) -> Frame:
        """The next file, read after the call (a file has no exposure time of its own)."""
        import cv2

        if self._next >= len(self.files):
            if not self.loop:
                raise CameraError(f"camera {self.name}: no more frames in {self.path}",
                                  self.name)
            self._next = 0
        file = self.files[self._next]
        self._next += 1
        started = time.monotonic()
        image = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise CameraError(f"camera {self.name}: cannot read image {file}", self.name)
        self._seq += 1
        return Frame(np.ascontiguousarray(image, dtype=np.uint8), started, self._seq)

    def _close(self) -> None:
        """Nothing is held open between grabs."""
