"""Camera backends: the sim TCP protocol against a scripted peer, OpenCV on a video file."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import OpenCVCamera, SimCamera
from drivers.errors import CameraError, CameraTimeout
from drivers.protocol.camera import (
    HEADER_SIZE,
    STATUS_NO_FRAME,
    STATUS_OK,
    TRIGGER_SIZE,
    FrameHeader,
    Trigger,
)
from tests.unit.drivers.fakes import LoopbackPeer


class ScriptedCameraPeer(LoopbackPeer):
    """Answers each trigger with the next action: "ok", "missing", "silent" or "wrong-id"."""

    thread_name = "camera-peer"

    def __init__(self, actions: list[str]) -> None:
        self.actions = actions
        self.triggers: list[Trigger] = []
        super().__init__()

    def _consume(self, buf: bytes, conn: socket.socket) -> bytes:
        while len(buf) >= TRIGGER_SIZE:
            trig, buf = Trigger.decode(buf[:TRIGGER_SIZE]), buf[TRIGGER_SIZE:]
            self.triggers.append(trig)
            action = self.actions.pop(0) if self.actions else "ok"
            if action == "silent":
                continue
            req = trig.req_id + (1 if action == "wrong-id" else 0)
            if action == "missing":
                conn.sendall(FrameHeader(STATUS_NO_FRAME, req, 0, 0, 0, 1.0, 0.0).encode())
                continue
            pixels = np.arange(12, dtype=np.uint8).reshape(3, 4)
            header = FrameHeader(STATUS_OK, req, len(self.triggers), 4, 3, 2.5, 0.001)
            conn.sendall(header.encode() + pixels.tobytes())
        return buf


@pytest.fixture
def peer() -> Iterator[ScriptedCameraPeer]:
    server = ScriptedCameraPeer([])
    try:
        yield server
    finally:
        server.close()


def test_sim_camera_grab_decodes_the_frame(peer: ScriptedCameraPeer) -> None:
    with SimCamera("127.0.0.1", peer.port, "bottom") as cam:
        frame = cam.grab(timeout=1.0)
    assert frame.image.shape == (3, 4) and frame.image.dtype == np.uint8
    assert frame.image[2, 3] == 11 and frame.device_timestamp == 2.5
    assert peer.triggers[0].camera == 1
    assert HEADER_SIZE == 40


def test_sim_camera_faults_are_typed_and_it_recovers(peer: ScriptedCameraPeer) -> None:
    peer.actions[:] = ["missing", "silent", "wrong-id", "ok"]
    with SimCamera("127.0.0.1", peer.port, "top") as cam:
        with pytest.raises(CameraError, match="no frame") as info:
            cam.grab(timeout=1.0)
        assert info.value.camera == "top"
        with pytest.raises(CameraTimeout) as timeout:
            cam.grab(timeout=0.1)
        assert isinstance(timeout.value, TimeoutError)
        with pytest.raises(CameraError, match="reply to trigger"):
            cam.grab(timeout=1.0)
        assert cam.grab(timeout=1.0).image.shape == (3, 4)


def test_sim_camera_unreachable_is_a_camera_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(CameraError):
        SimCamera("127.0.0.1", port, "top", connect_timeout=0.5)
    with pytest.raises(ValueError):
        SimCamera("127.0.0.1", port, "side")


def test_opencv_camera_reads_a_video_file_as_mono8(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (64, 48))
    for level in (50, 100, 150):
        writer.write(np.full((48, 64, 3), level, np.uint8))
    writer.release()
    cam = OpenCVCamera(str(path), name="usb")
    try:
        levels = [int(cam.grab().image[10, 10]) for _ in range(3)]
        assert levels == pytest.approx([50, 100, 150], abs=3)
        with pytest.raises(CameraError) as info:
            cam.grab()
        assert info.value.camera == "usb"
    finally:
        cam.close()
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(str(tmp_path / "none.avi"))
