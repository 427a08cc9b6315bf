"""Loopback TCP camera protocol of the chipcell simulated cameras (pure codec, no I/O).

One TCP connection carries any number of software-triggered grabs, one at a time.

Trigger (client -> server), 12 bytes, little-endian::

    magic   4s   b"CCTR"
    version u8   1
    camera  u8   0 = top (down-looking), 1 = bottom (up-looking)
    flags   u16  0 (reserved)
    req_id  u32  echoed in the reply

Frame (server -> client): a 40-byte header, then ``width * height`` bytes of mono8 pixels,
row-major, top row first::

    magic      4s   b"CCFR"
    version    u8   1
    status     u8   0 ok, 1 no frame (camera fault), 2 unknown camera, 3 bad request
    flags      u16  bit 0: the stage moved during exposure (motion blur)
    req_id     u32  the trigger's req_id
    seq        u32  frame counter of that camera
    width      u16  pixels
    height     u16  pixels
    timestamp  f64  exposure start, machine clock (s)
    exposure   f64  exposure time (s)
    reserved   u32  0

When ``status`` is not 0, width and height are 0 and no pixels follow.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

TRIGGER_MAGIC = b"CCTR"
FRAME_MAGIC = b"CCFR"
VERSION = 1

CAMERA_TOP = 0
CAMERA_BOTTOM = 1
CAMERA_IDS: dict[str, int] = {"top": CAMERA_TOP, "bottom": CAMERA_BOTTOM}

STATUS_OK = 0
STATUS_NO_FRAME = 1
STATUS_UNKNOWN_CAMERA = 2
STATUS_BAD_REQUEST = 3
STATUS_TEXT: dict[int, str] = {
    STATUS_OK: "ok",
    STATUS_NO_FRAME: "no frame (camera fault)",
    STATUS_UNKNOWN_CAMERA: "unknown camera",
    STATUS_BAD_REQUEST: "bad request",
}

FLAG_MOTION_BLUR = 1

_TRIGGER = struct.Struct("<4sBBHI")
_HEADER = struct.Struct("<4sBBHIIHHddI")
TRIGGER_SIZE = _TRIGGER.size  # 12
HEADER_SIZE = _HEADER.size  # 40
MAX_PIXELS = 8192 * 8192


class CameraFrameError(ValueError):
    """Bytes that do not decode as a trigger or a frame header."""


@dataclass(frozen=True)
class Trigger:
    """A software trigger for one camera."""

    camera: int
    req_id: int

    def encode(self) -> bytes:
        return _TRIGGER.pack(TRIGGER_MAGIC, VERSION, self.camera, 0, self.req_id & 0xFFFFFFFF)

    @classmethod
    def decode(cls, data: bytes) -> Trigger:
        if len(data) != TRIGGER_SIZE:
            raise CameraFrameError(f"trigger must be {TRIGGER_SIZE} bytes, got {len(data)}")
        magic, version, camera, _flags, req_id = _TRIGGER.unpack(data)
        if magic != TRIGGER_MAGIC or version != VERSION:
            raise CameraFrameError(f"bad trigger magic/version {magic!r}/{version}")
        return cls(camera, req_id)


@dataclass(frozen=True)
class FrameHeader:
    """Header of a frame reply; ``payload_size`` bytes of pixels follow it."""

    status: int
    req_id: int
    seq: int
    width: int
    height: int
    timestamp: float
    exposure: float
    flags: int = 0

    @property
    def payload_size(self) -> int:
        return self.width * self.height if self.status == STATUS_OK else 0

    def encode(self) -> bytes:
        return _HEADER.pack(FRAME_MAGIC, VERSION, self.status, self.flags,
                            self.req_id & 0xFFFFFFFF, self.seq & 0xFFFFFFFF, self.width,
                            self.height, self.timestamp, self.exposure, 0)

    @classmethod
    def decode(cls, data: bytes) -> FrameHeader:
        if len(data) != HEADER_SIZE:
            raise CameraFrameError(f"frame header must be {HEADER_SIZE} bytes, got {len(data)}")
        (magic, version, status, flags, req_id, seq, width, height, timestamp, exposure,
         _reserved) = _HEADER.unpack(data)
        if magic != FRAME_MAGIC or version != VERSION:
            raise CameraFrameError(f"bad frame magic/version {magic!r}/{version}")
        if status not in STATUS_TEXT:
            raise CameraFrameError(f"unknown frame status {status}")
        if status == STATUS_OK and not 0 < width * height <= MAX_PIXELS:
            raise CameraFrameError(f"implausible frame size {width}x{height}")
        return cls(status, req_id, seq, width, height, timestamp, exposure, flags)
