"""The world faults of the fault board (camera, vacuum, e-stop, door, missing die), injected
through the control endpoint of a running ``chipcell-sim`` and seen only on the real wires, as
an independent client would: a raw TCP camera client, a plain pyserial IO board client, and
pymodbus / raw CANopen SDO frames to put the nozzle on a die.

Drive and bus faults (drive alarm, silent drive, Modbus exceptions, CAN frame loss, the
e-stop's drive alarms) are shown on the wire in ``test_sim_process.py``."""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
import serial
from pymodbus.client import ModbusTcpClient

from drivers.protocol import az_map, cia402
from drivers.protocol import camera as cam
from drivers.protocol import ioboard as io
from drivers.protocol.az_map import ORIENTAL_AZ as M
from tests.support.simproc import SimProcess

READ_TIMEOUT = 3.0  # s, real time, for every socket / serial read
OPEN_KPA, SEALED_KPA, SUPPLY_KPA = 15.0, 60.0, 80.0  # sim defaults (machine picture)
KPA_TOLERANCE = 2.5  # kPa: sensor noise is ~0.3 kPa rms


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10", truth=True) as proc:
        yield proc


@pytest.fixture
def clean(sim: SimProcess) -> Iterator[SimProcess]:
    """The module's sim with every fault cleared before and after the test."""
    _fault(sim, kind="clear")
    yield sim
    _fault(sim, kind="clear")


def _fault(sim: SimProcess, **command: Any) -> dict[str, Any]:
    reply = sim.control({"cmd": "fault", **command})
    assert reply["ok"], reply
    return reply


# --- camera: raw TCP client ---------------------------------------------------------------
def _recv_exactly(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            raise ConnectionError(f"camera server closed after {len(data)} of {size} bytes")
        data += chunk
    return data


def _grab(sock: socket.socket, camera: int, req_id: int) -> tuple[cam.FrameHeader, bytes]:
    sock.sendall(cam.Trigger(camera, req_id).encode())
    header = cam.FrameHeader.decode(_recv_exactly(sock, cam.HEADER_SIZE))
    assert header.req_id == req_id
    return header, _recv_exactly(sock, header.payload_size)


def _nothing_more(sock: socket.socket, wait: float = 0.2) -> bool:
    """True if the server sends no further byte within ``wait`` s."""
    sock.settimeout(wait)
    try:
        return sock.recv(1) == b""  # b"" would be a hang-up: also nothing more
    except TimeoutError:
        return True
    finally:
        sock.settimeout(READ_TIMEOUT)


def _camera(sim: SimProcess) -> socket.socket:
    ep = sim.ready["camera"]
    return socket.create_connection((ep["host"], ep["port"]), timeout=READ_TIMEOUT)


def _is_normal(header: cam.FrameHeader, pixels: bytes) -> bool:
    return (header.status == cam.STATUS_OK and len(pixels) == header.width * header.height > 0
            and any(pixels))


@pytest.mark.parametrize("camera", ["top", "bottom"])
def test_camera_black_frames_then_normal(clean: SimProcess, camera: str) -> None:
    cam_id = cam.CAMERA_IDS[camera]
    with _camera(clean) as sock:
        header, pixels = _grab(sock, cam_id, 1)
        assert _is_normal(header, pixels), "a frame before the fault is not a normal image"
        _fault(clean, kind="camera_black", camera=camera, count=2)
        for req_id in (2, 3):
            black, pixels = _grab(sock, cam_id, req_id)
            assert black.status == cam.STATUS_OK
            assert (black.width, black.height) == (header.width, header.height)
            assert len(pixels) == black.width * black.height and not any(pixels)
            assert black.seq > header.seq
        after, pixels = _grab(sock, cam_id, 4)
        assert _is_normal(after, pixels), "the frame after the fault count is still black"
        assert after.seq > black.seq


@pytest.mark.parametrize("camera", ["top", "bottom"])
def test_camera_missing_frame_then_normal(clean: SimProcess, camera: str) -> None:
    cam_id = cam.CAMERA_IDS[camera]
    other = cam.CAMERA_IDS["bottom" if camera == "top" else "top"]
    with _camera(clean) as sock:
        _fault(clean, kind="camera_missing", camera=camera, count=1)
        header, _ = _grab(sock, other, 10)  # the other camera is not affected
        assert header.status == cam.STATUS_OK
        sock.sendall(cam.Trigger(cam_id, 11).encode())
        missing = cam.FrameHeader.decode(_recv_exactly(sock, cam.HEADER_SIZE))
        assert (missing.status, missing.req_id) == (cam.STATUS_NO_FRAME, 11)
        assert (missing.width, missing.height, missing.payload_size) == (0, 0, 0)
        assert _nothing_more(sock), "pixels followed a no-frame header"
        after, pixels = _grab(sock, cam_id, 12)
        assert _is_normal(after, pixels), "the grab after the missing frame is not normal"


# --- IO board: plain pyserial client ------------------------------------------------------
class IoClient:
    """A pyserial client of the IO board line protocol (codec of drivers/protocol/ioboard)."""

    def __init__(self, port: serial.Serial) -> None:
        self.port = port
        self.seq = 0

    def ask(self, command: str, *args: str) -> io.Reply:
        self.seq = (self.seq + 1) % 256
        self.port.write(io.Request(self.seq, command, args).encode())
        line = self.port.readline()
        if not line.endswith(b"\n"):
            raise TimeoutError(f"IO board: no reply to {command} {args} within "
                               f"{READ_TIMEOUT} s (got {line!r})")
        reply = io.decode_reply(line)
        assert reply.seq == self.seq, reply
        return reply

    def get(self, name: str) -> str:
        reply = self.ask("GET", name)
        assert reply.ok, reply
        return reply.values[name]

    def kpa(self, name: str) -> float:
        return float(self.get(name))

    def set(self, name: str, value: int) -> io.Reply:
        return self.ask("SET", name, str(value))


@pytest.fixture
def board(clean: SimProcess) -> Iterator[IoClient]:
    ep = clean.ready["io"]
    with serial.Serial(ep["port"], ep["baudrate"], timeout=READ_TIMEOUT) as port:
        client = IoClient(port)
        yield client
        client.set("VAC", 0)


def _settles(read: Callable[[], float], target: float, timeout: float = 3.0) -> float:
    """Poll ``read`` until it is within KPA_TOLERANCE of ``target``; the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = read()
        if abs(value - target) <= KPA_TOLERANCE:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"reading {value} kPa never came within {KPA_TOLERANCE} kPa "
                               f"of {target} kPa in {timeout} s")
        time.sleep(0.02)


def test_vacuum_leak_lowers_the_nozzle_vacuum_until_cleared(clean: SimProcess,
                                                             board: IoClient) -> None:
    assert board.set("VAC", 1).values == {"VAC": "1"}
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA)  # open nozzle, no die
    _fault(clean, kind="vacuum_leak", kpa=10.0)
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA - 10.0)
    assert abs(board.kpa("SUPPLY_KPA") - SUPPLY_KPA) <= KPA_TOLERANCE  # a leak, not the supply
    _fault(clean, kind="clear")
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA)


def test_vacuum_supply_sets_supply_and_scales_the_vacuum(clean: SimProcess,
                                                        board: IoClient) -> None:
    assert board.set("VAC", 1).ok
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA)
    _settles(lambda: board.kpa("SUPPLY_KPA"), SUPPLY_KPA)
    _fault(clean, kind="vacuum_supply", kpa=40.0)
    _settles(lambda: board.kpa("SUPPLY_KPA"), 40.0)
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA * 40.0 / SUPPLY_KPA)
    _fault(clean, kind="clear")
    _settles(lambda: board.kpa("SUPPLY_KPA"), SUPPLY_KPA)
    _settles(lambda: board.kpa("VAC_KPA"), OPEN_KPA)


def test_estop_input_follows_the_fault(clean: SimProcess, board: IoClient) -> None:
    assert board.get("ESTOP") == "0"
    _fault(clean, kind="estop", on=True)
    assert board.get("ESTOP") == "1"
    refused = board.set("INDEX", 1)
    assert not refused.ok and refused.code == io.ERR_INTERLOCK, refused
    _fault(clean, kind="estop", on=False)
    assert board.get("ESTOP") == "0"


def test_door_open_refuses_index_until_closed(clean: SimProcess, board: IoClient) -> None:
    assert board.get("DOOR") == "0"
    _fault(clean, kind="door", open=True)
    assert board.get("DOOR") == "1"
    refused = board.set("INDEX", 1)
    assert not refused.ok and refused.code == io.ERR_INTERLOCK and "door" in refused.text
    assert board.get("INDEX") == "0"
    _fault(clean, kind="door", open=False)
    assert board.get("DOOR") == "0"
    assert board.set("INDEX", 1).values == {"INDEX": "1"}
    deadline = time.monotonic() + 5.0  # ~1.5 s machine time at 10x
    while board.get("INDEX_DONE") != "1":
        assert time.monotonic() < deadline, "the index never finished after the door closed"
        time.sleep(0.02)


# --- missing die: a real pick over Modbus, CANopen and the IO board -----------------------
class Gantry:
    """X/Y over Modbus TCP (pymodbus), Z over raw CANopen SDO frames (python-can)."""

    MM = 10000  # counts per mm, x, y and z

    def __init__(self, ready: dict[str, Any]) -> None:
        ep = ready["modbus"]["tcp"]
        self.devices: dict[str, int] = ready["modbus"]["devices"]
        self.modbus = ModbusTcpClient(ep["host"], port=ep["port"], timeout=READ_TIMEOUT,
                                      retries=0)
        if not self.modbus.connect():
            raise ConnectionError("Modbus TCP connect failed")
        hub = ready["can"]["socketcand"]
        self.z_node: int = ready["can"]["nodes"]["z"]
        self.bus = can.Bus(interface="socketcand", host=hub["host"], port=hub["port"],
                           channel=hub["channel"], tcp_tune=True)

    def close(self) -> None:
        self.modbus.close()
        self.bus.shutdown()

    # Modbus
    def _status(self, device: int) -> int:
        r = self.modbus.read_holding_registers(M.output_status.address, count=2,
                                               device_id=device)
        assert not r.isError(), r
        return int(r.registers[1])

    def _wait_output(self, device: int, bit: int, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while not self._status(device) & bit:
            if time.monotonic() > deadline:
                raise TimeoutError(f"device {device}: output bit {bit:#06x} never set")
            time.sleep(0.01)

    def _pulse(self, device: int, bit: int) -> None:
        for value in (bit, 0):
            r = self.modbus.write_register(M.input_command.address + 1, value, device_id=device)
            assert not r.isError(), r

    def home_xy(self) -> None:
        for device in self.devices.values():
            self._pulse(device, az_map.INPUT_ZHOME)
        for device in self.devices.values():
            self._wait_output(device, az_map.OUTPUT_HOME_END)

    def move_xy(self, x: float, y: float) -> None:
        for name, target in (("x", x), ("y", y)):
            words: list[int] = []
            for value in (0, az_map.OPERATION_ABSOLUTE, round(target * self.MM),
                          2_000_000, 20_000_000, 20_000_000, 1000, 1):
                words.extend(az_map.split32(value))
            r = self.modbus.write_registers(M.operation_data_number.address, words,
                                            device_id=self.devices[name])
            assert not r.isError(), r
        for name in ("x", "y"):
            self._wait_output(self.devices[name], az_map.OUTPUT_IN_POS)

    # CANopen (expedited SDO by raw frames)
    def _sdo_reply(self, timeout: float = 1.0) -> can.Message:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and msg.arbitration_id == 0x580 + self.z_node:
                return msg
        raise TimeoutError(f"node {self.z_node}: no SDO reply within {timeout} s")

    def _write(self, index: int, value: int, size: int) -> None:
        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        data = struct.pack("<BHB", command, index, 0) + value.to_bytes(
            size, "little", signed=value < 0).ljust(4, b"\0")
        self.bus.send(can.Message(arbitration_id=0x600 + self.z_node, is_extended_id=False,
                                  data=data))
        reply = self._sdo_reply()
        assert reply.data[0] == 0x60, f"SDO write {index:#06x} aborted: {bytes(reply.data)!r}"

    def _statusword(self) -> int:
        self.bus.send(can.Message(arbitration_id=0x600 + self.z_node, is_extended_id=False,
                                  data=struct.pack("<BHB4x", 0x40, 0x6041, 0)))
        return int(struct.unpack("<H", bytes(self._sdo_reply().data[4:6]))[0])

    def _wait_statusword(self, mask: int, value: int, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while (sw := self._statusword()) & mask != value:
            if time.monotonic() > deadline:
                raise TimeoutError(f"z statusword {sw:#06x} never had {value:#06x} & {mask:#06x}")
            time.sleep(0.01)

    def enable_and_home_z(self) -> None:
        for cw in (0x06, 0x07, 0x0F):
            self._write(0x6040, cw, 2)
        self._wait_statusword(0x6F, 0x27)  # operation enabled
        self._write(0x6060, cia402.MODE_HOMING, 1)
        self._write(0x6040, 0x1F, 2)
        self._wait_statusword(cia402.SW_SET_POINT_ACK | cia402.SW_TARGET_REACHED,
                              cia402.SW_SET_POINT_ACK | cia402.SW_TARGET_REACHED)
        self._write(0x6040, 0x0F, 2)
        self._write(0x6060, cia402.MODE_PROFILE_POSITION, 1)

    def move_z(self, z: float) -> None:
        self._write(0x607A, round(z * self.MM), 4)
        self._write(0x6040, 0x3F, 2)  # new set-point, change immediately
        self._wait_statusword(cia402.SW_SET_POINT_ACK, cia402.SW_SET_POINT_ACK)
        self._write(0x6040, 0x0F, 2)
        self._wait_statusword(cia402.SW_SET_POINT_ACK | cia402.SW_TARGET_REACHED,
                              cia402.SW_TARGET_REACHED)


def _die(truth: dict[str, Any], die_id: str) -> dict[str, Any]:
    (die,) = [d for d in truth["dies"] if d["id"] == die_id]
    return die


def _pick_at(gantry: Gantry, board: IoClient, die: dict[str, Any]) -> float:
    """Nozzle over ``die`` at pick height, vacuum on; the settled VAC_KPA reading."""
    gantry.move_z(0.0)
    gantry.move_xy(die["x"], die["y"])
    gantry.move_z(-8.0)
    assert board.set("VAC", 1).ok
    time.sleep(0.05)  # 0.5 s machine time: 25 vacuum time constants
    return board.kpa("VAC_KPA")


def test_die_missing_at_pick_over_the_wire() -> None:
    """A die marked missing is not picked: VAC_KPA stays at the open-nozzle level and the
    truth records it; its neighbour, untouched by the fault, is picked (sealed level)."""
    with SimProcess("--time-scale", "10", "--seed", "5", truth=True) as sim:
        start = sim.truth()
        dies = [d for d in start["dies"] if not d["missing"] and d["state"] == "on_wafer"]
        # two present dies side by side in one row
        victim, neighbour = next((a, b) for a in dies for b in dies
                                 if (b["row"], b["col"]) == (a["row"], a["col"] + 1))
        gantry = Gantry(sim.ready)
        ep = sim.ready["io"]
        try:
            with serial.Serial(ep["port"], ep["baudrate"], timeout=READ_TIMEOUT) as port:
                board = IoClient(port)
                gantry.home_xy()
                gantry.enable_and_home_z()
                _fault(sim, kind="die_missing", die=victim["id"])
                assert not _die(sim.truth(), victim["id"])["missing"]  # only at pick
                kpa = _pick_at(gantry, board, victim)
                truth = sim.truth()
                tip = truth["nozzle"]["tip"]
                assert math.dist(tip, (victim["x"], victim["y"])) < 0.15  # it was in reach
                assert abs(kpa - OPEN_KPA) <= KPA_TOLERANCE, f"VAC_KPA {kpa}: a die sealed"
                gone = _die(truth, victim["id"])
                assert gone["missing"] and gone["state"] == "on_wafer"
                assert truth["nozzle"]["carrying"] is None
                events = [f for f in truth["faults"] if f["kind"] == "die_missing"]
                assert {f.get("source") for f in events} == {"injected", "world"}
                assert any(victim["id"] in f["detail"] for f in events)

                assert board.set("VAC", 0).ok
                kpa = _pick_at(gantry, board, neighbour)
                assert abs(kpa - SEALED_KPA) <= KPA_TOLERANCE, f"VAC_KPA {kpa}: no die sealed"
                picked = sim.truth()
                assert _die(picked, neighbour["id"])["state"] == "on_nozzle"
                assert picked["nozzle"]["carrying"] == neighbour["id"]
                assert not any(f["kind"] == "crash" for f in picked["faults"])
                gantry.move_z(0.0)
        finally:
            gantry.close()


def test_clear_also_drops_a_pending_die_missing(clean: SimProcess) -> None:
    die_id = clean.truth()["dies"][-1]["id"]
    _fault(clean, kind="die_missing", die=die_id)
    assert clean.control({"cmd": "status"})["faults"]["missing_dies"] == [die_id]
    _fault(clean, kind="clear")
    assert clean.control({"cmd": "status"})["faults"]["missing_dies"] == []
