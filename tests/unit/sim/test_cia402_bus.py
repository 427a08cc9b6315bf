"""The CAN side under the CiA 402 drives: hub, socketcand server and SLCAN adapter, byte level."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator

import can
import pytest

from sim.can_bus import CanHub, HubBus
from sim.can_hub import SocketcandServer, format_frame, parse_send
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.slcan_adapter import SlcanAdapter, decode_frame, encode_frame


def _msg(ident: int, data: bytes, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=extended)


# --- codecs ---------------------------------------------------------------------------------
def test_socketcand_codec() -> None:
    msg = parse_send("send 183 6 37 6 0 0 1 ff")
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == \
        (0x183, bytes([0x37, 6, 0, 0, 1, 0xFF]), False)
    assert parse_send("send 1ABCDEF0 0").is_extended_id
    for bad in ("send 183 2 01", "send 800 0", "send 183 9 0 0 0 0 0 0 0 0 0", "frame 1 2"):
        with pytest.raises(ValueError):
            parse_send(bad)
    out = _msg(0x80, b"")
    out.timestamp = 12.5
    assert format_frame(out) == b"< frame 080 12.500000  >"
    out = _msg(0x12345, b"\x01\xab", extended=True)
    out.timestamp = 1.0000004
    assert format_frame(out) == b"< frame 00012345 1.000000 01AB >"


def test_slcan_codec() -> None:
    assert encode_frame(_msg(0x603, b"\x40\x41\x60\x00")) == b"t603440416000\r"
    assert encode_frame(_msg(0x1FFFFFFF, b"", extended=True)) == b"T1FFFFFFF0\r"
    msg = decode_frame("t1836211000000000")
    assert (msg.arbitration_id, bytes(msg.data)) == (0x183, bytes.fromhex("211000000000"))
    assert decode_frame("r7001").is_remote_frame
    for bad in ("t18", "t1832AA", "t9000", "x1231AA", "t1839" + "00" * 9):
        with pytest.raises(ValueError):
            decode_frame(bad)


# --- hub --------------------------------------------------------------------------------------
def test_hub_relays_to_every_other_port_and_loses_frames_on_demand() -> None:
    clock = ManualClock()
    faults = FaultBoard(clock=clock.now)
    hub = CanHub(faults)
    a, b = HubBus(hub), HubBus(hub)
    try:
        a.send(_msg(0x123, b"\x01"))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01"
        assert a.recv(0.05) is None  # no echo to the sender
        faults.apply({"kind": "can_frame_loss", "count": 1})
        a.send(_msg(0x124, b""))
        a.send(_msg(0x125, b""))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x125
        assert hub.frames_dropped == 1
    finally:
        a.shutdown()
        b.shutdown()


# --- socketcand server ------------------------------------------------------------------------
@pytest.fixture
def hub_server() -> Iterator[tuple[CanHub, SocketcandServer]]:
    hub = CanHub()
    server = SocketcandServer(hub)
    server.start()
    try:
        yield hub, server
    finally:
        server.close()


def _read_until(sock: socket.socket, marker: bytes, timeout: float = 2.0) -> bytes:
    sock.settimeout(timeout)
    data = b""
    while marker not in data:
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data


def test_socketcand_handshake_and_relay(hub_server: tuple[CanHub, SocketcandServer]) -> None:
    hub, server = hub_server
    local = HubBus(hub)
    try:
        with socket.create_connection((server.host, server.port), timeout=2.0) as raw:
            assert _read_until(raw, b">") == b"< hi >"
            raw.sendall(b"< open can1 >")
            assert b"error" in _read_until(raw, b">")
            raw.sendall(b"< open can0 >")
            assert _read_until(raw, b">") == b"< ok >"
            raw.sendall(b"< rawmode >")
            assert _read_until(raw, b">") == b"< ok >"
            raw.sendall(b"< send 705 1 7f >< send 706 1 0")
            got = local.recv(1.0)
            assert got is not None and got.arbitration_id == 0x705 and bytes(got.data) == b"\x7f"
            raw.sendall(b"0 >")  # the rest of a message split across writes
            got = local.recv(1.0)
            assert got is not None and got.arbitration_id == 0x706
            local.send(_msg(0x585, b"\x43\x00\x10\x00"))
            assert b"< frame 585 " in _read_until(raw, b"43001000 >")
        # python-can's own client on the same server
        client = can.Bus(interface="socketcand", host=server.host, port=server.port,
                         channel="can0", tcp_tune=True)
        try:
            client.send(_msg(0x181, b"\x01\x02"))
            got = local.recv(1.0)
            assert got is not None and bytes(got.data) == b"\x01\x02"
            local.send(_msg(0x201, b"\x0f\x00"))
            echo = client.recv(1.0)
            assert echo is not None and echo.arbitration_id == 0x201
        finally:
            client.shutdown()
    finally:
        local.shutdown()


# --- SLCAN adapter ----------------------------------------------------------------------------
@pytest.fixture
def adapter() -> Iterator[tuple[CanHub, SlcanAdapter]]:
    hub = CanHub()
    slcan = SlcanAdapter(hub)
    slcan.start()
    try:
        yield hub, slcan
    finally:
        slcan.close()


def test_slcan_commands(adapter: tuple[CanHub, SlcanAdapter]) -> None:
    _, slcan = adapter
    assert slcan.command("t1230") == b"\a"  # closed
    assert slcan.command("S6") == b"\r"
    assert slcan.command("O") == b"\r"
    assert slcan.command("O") == b"\a"
    assert slcan.command("S4") == b"\a"  # not while open
    assert slcan.command("V") == b"V1013\r"
    assert slcan.command("t1230") == b"z\r"
    assert slcan.command("T000001230") == b"Z\r"
    assert slcan.command("t12") == b"\a"
    assert slcan.command("?") == b"\a"
    assert slcan.command("C") == b"\r"
    assert slcan.command("S4") == b"\r" and slcan.command("O") == b"\r"
    assert slcan.command("t1230") == b"\a"  # 125 kbit/s on a 500 kbit/s bus


def test_slcan_over_its_pty_with_python_can(adapter: tuple[CanHub, SlcanAdapter]) -> None:
    hub, slcan = adapter
    local = HubBus(hub)
    client = can.Bus(interface="slcan", channel=slcan.path, bitrate=500000, sleep_after_open=0)
    try:
        client.send(_msg(0x603, b"\x40\x00\x10\x00\x00\x00\x00\x00"))
        got = local.recv(1.0)
        assert got is not None and got.arbitration_id == 0x603 and len(got.data) == 8
        local.send(_msg(0x583, b"\x43\x00\x10\x00\x92\x01\x02\x00"))
        deadline = time.monotonic() + 1.0
        reply = None
        while reply is None and time.monotonic() < deadline:
            reply = client.recv(0.1)
        assert reply is not None and reply.arbitration_id == 0x583
        assert bytes(reply.data) == b"\x43\x00\x10\x00\x92\x01\x02\x00"
    finally:
        client.shutdown()
        local.shutdown()
    assert os.path.exists(slcan.path)
