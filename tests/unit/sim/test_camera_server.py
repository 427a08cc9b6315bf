"""Camera server on loopback TCP: frames, faults on the wire, bad requests, several clients."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.protocol import camera as proto
from sim.camera_server import CameraServer
from sim.faults import FaultBoard
from sim.world import World
from tests.unit.sim.world_fakes import FakeAxis, make_world


@pytest.fixture
def served() -> Iterator[tuple[CameraServer, World, dict[str, FakeAxis], FaultBoard]]:
    world, axes, _, faults = make_world(seed=3)
    server = CameraServer(world)
    server.start()
    yield server, world, axes, faults
    server.close()


def _recv(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            break
        data += chunk
    return data


def _grab(sock: socket.socket, camera: int, req_id: int) -> tuple[proto.FrameHeader, np.ndarray]:
    sock.sendall(proto.Trigger(camera, req_id).encode())
    header = proto.FrameHeader.decode(_recv(sock, proto.HEADER_SIZE))
    pixels = _recv(sock, header.payload_size)
    image = np.frombuffer(pixels, dtype=np.uint8).reshape(header.height, header.width) \
        if header.payload_size else np.zeros((0, 0), np.uint8)
    return header, image


def _connect(server: CameraServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
    return sock


def test_top_and_bottom_frames(served: tuple) -> None:
    server, world, axes, _ = served
    axes["x"].value, axes["y"].value = 60.0, 20.0  # the fiducial under the top camera
    with _connect(server) as sock:
        top, image = _grab(sock, proto.CAMERA_TOP, 41)
        assert (top.status, top.req_id, top.seq, top.width, top.height) == (0, 41, 1, 800, 800)
        assert top.exposure == world.config.top_camera.exposure
        assert top.flags == 0
        assert image.max() > 150  # the bright cross
        bottom, image = _grab(sock, proto.CAMERA_BOTTOM, 42)
        assert (bottom.status, bottom.width, bottom.height, bottom.seq) == (0, 640, 640, 1)
        again, _ = _grab(sock, proto.CAMERA_TOP, 43)
        assert again.seq == 2 and again.timestamp > top.timestamp


def test_black_and_missing_frames_from_the_fault_board(served: tuple) -> None:
    server, _, axes, faults = served
    axes["x"].value, axes["y"].value = 60.0, 20.0
    faults.apply({"kind": "camera_black", "camera": "top", "count": 1})
    faults.apply({"kind": "camera_missing", "camera": "bottom", "count": 1})
    with _connect(server) as sock:
        header, image = _grab(sock, proto.CAMERA_TOP, 1)
        assert header.status == proto.STATUS_OK and image.shape == (800, 800)
        assert image.max() == 0
        header, image = _grab(sock, proto.CAMERA_BOTTOM, 2)
        assert (header.status, header.payload_size) == (proto.STATUS_NO_FRAME, 0)
        header, image = _grab(sock, proto.CAMERA_TOP, 3)  # the fault was for one frame only
        assert image.max() > 150
        header, _ = _grab(sock, proto.CAMERA_BOTTOM, 4)
        assert header.status == proto.STATUS_OK


def test_motion_flag_when_the_stage_moves(served: tuple) -> None:
    server, _world, axes, _ = served
    axes["x"].move_linear(0.0, 0.0, 300.0, 1.0)
    with _connect(server) as sock:
        header, _ = _grab(sock, proto.CAMERA_TOP, 5)
        assert header.flags & proto.FLAG_MOTION_BLUR


def test_unknown_camera_and_bad_request(served: tuple) -> None:
    server = served[0]
    with _connect(server) as sock:
        header, _ = _grab(sock, 7, 9)
        assert (header.status, header.req_id) == (proto.STATUS_UNKNOWN_CAMERA, 9)
        sock.sendall(b"GET / HTTP/1.0\r\n")
        header = proto.FrameHeader.decode(_recv(sock, proto.HEADER_SIZE))
        assert header.status == proto.STATUS_BAD_REQUEST
        assert sock.recv(1) == b""  # then the server closes the connection


def test_two_clients_at_once(served: tuple) -> None:
    server = served[0]
    with _connect(server) as a, _connect(server) as b:
        a.sendall(proto.Trigger(proto.CAMERA_BOTTOM, 1).encode())
        b.sendall(proto.Trigger(proto.CAMERA_BOTTOM, 2).encode())
        ha = proto.FrameHeader.decode(_recv(a, proto.HEADER_SIZE))
        hb = proto.FrameHeader.decode(_recv(b, proto.HEADER_SIZE))
        assert len(_recv(a, ha.payload_size)) == len(_recv(b, hb.payload_size)) == 640 * 640
        assert {ha.seq, hb.seq} == {1, 2}
