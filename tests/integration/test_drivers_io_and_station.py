"""The IO board over a pty (the sim's board, and a peer of ours that garbles checksums), and a
whole Station on ``chipcell-sim``: motion safety refuses moves and nothing reaches the drives."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest

from controller.demo.ready import sim_drivers
from drivers.axis import move_together, wait_all
from drivers.errors import InterlockViolation, IoBoardError, LimitViolation, NotHomed
from drivers.ioboard import IoBoard
from drivers.protocol import ioboard as proto
from drivers.station import Station
from sim.pty_bridge import PtyEndpoint
from tests.support.simproc import SimProcess


class GarblingPeer:
    """An IO board stand-in on a pty: answers PING/GET, corrupting the checksum of the next
    ``garble`` replies."""

    def __init__(self) -> None:
        self.endpoint = PtyEndpoint()
        self.garble = 0
        self.requests = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="garbling-peer", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            buffer += self.endpoint.read(0.02)
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                request = proto.decode_request(line + b"\n")
                self.requests += 1
                values = ({"banner": "CHIPCELL-IO 1"} if request.command == "PING"
                          else {request.args[0]: "42.5"})
                reply = proto.Reply(request.seq, True, values).encode()
                if self.garble > 0:
                    self.garble -= 1
                    reply = reply[:-3] + (b"00" if reply[-3:-1] != b"00" else b"11") + b"\n"
                self.endpoint.write(reply)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.endpoint.close()


def test_io_reply_with_bad_checksum_raises_then_recovers() -> None:
    peer = GarblingPeer()
    try:
        board = IoBoard.open(peer.endpoint.path, timeout=0.2, retries=2)
        try:
            assert board.ping() == "CHIPCELL-IO 1"
            peer.garble = 1  # one bad reply: retried transparently
            assert board.vacuum_kpa() == pytest.approx(42.5)
            peer.garble = 3  # every try garbled: typed error after 3 tries
            before = peer.requests
            with pytest.raises(IoBoardError) as info:
                board.vacuum_kpa()
            assert info.value.code == proto.ERR_CHECKSUM
            assert peer.requests - before == 3
            assert board.supply_kpa() == pytest.approx(42.5)  # same object, recovered
        finally:
            board.close()
    finally:
        peer.close()


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10") as proc:
        yield proc


@pytest.fixture
def station(sim: SimProcess) -> Iterator[Station]:
    st = Station.connect(sim_drivers(sim.ready))
    try:
        yield st
    finally:
        st.close()


def sim_axes(sim: SimProcess) -> dict[str, Any]:
    axes: dict[str, Any] = sim.control({"cmd": "status"})["axes"]
    return axes


def test_move_before_homing_is_refused_and_the_drive_does_not_move(sim: SimProcess,
                                                                    station: Station) -> None:
    # first test of the module: the fresh sim's axes are not homed
    before = sim_axes(sim)
    for name, target in (("x", 10.0), ("z", -2.0), ("theta", 5.0)):
        with pytest.raises(NotHomed):
            station.axes[name].move_to(target)
    after = sim_axes(sim)
    for name in ("x", "z", "theta"):
        assert not after[name]["moving"]
        assert after[name]["position"] == pytest.approx(before[name]["position"], abs=1e-9)


def test_io_board_on_the_sim(sim: SimProcess, station: Station) -> None:
    io = station.io
    io.set_vacuum(True)
    assert io.status().vacuum
    io.set_vacuum(False)
    io.set_light("top", 120)
    assert io.status().light_top == 120
    assert io.supply_kpa() > 50.0 and not io.estop() and not io.door_open()
    reply = sim.control({"cmd": "fault", "kind": "door", "open": True})
    assert reply["ok"]
    try:
        assert io.door_open()
        with pytest.raises(IoBoardError) as info:
            io.start_index()
        assert info.value.code == proto.ERR_INTERLOCK
    finally:
        sim.control({"cmd": "fault", "kind": "door", "open": False})
    assert not io.door_open()


def test_soft_limit_and_z_down_interlock_refuse_and_nothing_moves(sim: SimProcess,
                                                                   station: Station) -> None:
    station.enable_all()
    station.home_all(timeout=10.0)
    ax = station.axes
    move_together({ax["x"]: 100.0, ax["y"]: 50.0, ax["theta"]: 10.0})
    wait_all(ax.values(), 5.0)
    before = sim_axes(sim)
    with pytest.raises(LimitViolation):
        ax["x"].move_to(300.001)
    with pytest.raises(LimitViolation):
        ax["theta"].move_to(-200.5)
    ax["z"].move_to(-8.0)
    ax["z"].wait_in_position(5.0)
    with pytest.raises(InterlockViolation):
        ax["y"].move_to(60.0)
    with pytest.raises(InterlockViolation):
        move_together({ax["x"]: 100.0, ax["y"]: 70.0})
    after = sim_axes(sim)
    for name in ("x", "y", "theta"):
        assert after[name]["position"] == pytest.approx(before[name]["position"], abs=1e-6)
        assert not after[name]["moving"]
    ax["x"].move_to(100.02)  # a correction inside the window is allowed with Z down
    ax["x"].wait_in_position(5.0)
    ax["z"].move_to(0.0)
    ax["z"].wait_in_position(5.0)
    ax["y"].move_to(60.0)
    ax["y"].wait_in_position(5.0)
    assert ax["y"].position == pytest.approx(60.0, abs=1e-3)


def test_grab_from_both_sim_cameras(station: Station) -> None:
    top, bottom = station.cameras["top"].grab(), station.cameras["bottom"].grab()
    assert top.image.shape == (800, 800) and bottom.image.shape == (640, 640)
    assert top.image.dtype.name == "uint8"
