"""The ``chipcell-sim`` process: ready line, clean exit on signals, bad config, and every
drive/bus fault of the fault board as a client sees it on the wire."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusIOException

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32
from tests.support.simproc import SimProcess, sim_command

_SCHEDULED = '[[faults.scheduled]]\nat = 0.0\nkind = "die_missing"\ndie = "W1-R00C01"\n'


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    config = tmp_path_factory.mktemp("simcfg") / "sim.toml"
    config.write_text(_SCHEDULED)
    with SimProcess("--time-scale", "10", "--seed", "7", "--config", str(config),
                    truth=True) as proc:
        yield proc


# --- helpers --------------------------------------------------------------------------------
def _modbus(sim: SimProcess, timeout: float = 1.0) -> ModbusTcpClient:
    ep = sim.ready["modbus"]["tcp"]
    client = ModbusTcpClient(ep["host"], port=ep["port"], timeout=timeout, retries=0)
    if not client.connect():
        raise ConnectionError("Modbus TCP connect failed")
    return client


def _read32(client: ModbusTcpClient, device: int, reg: az_map.Register) -> int:
    r = client.read_holding_registers(reg.address, count=2, device_id=device)
    assert not r.isError(), r
    return join32(r.registers[0], r.registers[1], reg.signed)


def _can(sim: SimProcess) -> can.BusABC:
    ep = sim.ready["can"]["socketcand"]
    return can.Bus(interface="socketcand", host=ep["host"], port=ep["port"],
                   channel=ep["channel"], tcp_tune=True)


def _recv(bus: can.BusABC, cob_id: int, timeout: float) -> can.Message | None:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and msg.arbitration_id == cob_id:
            return msg
    return None


def _sdo_upload(bus: can.BusABC, node: int, index: int, sub: int = 0,
                timeout: float = 0.5) -> bytes | None:
    """Expedited SDO upload by raw frames; the 4 data bytes, or None if no reply came."""
    bus.send(can.Message(arbitration_id=0x600 + node, is_extended_id=False,
                         data=struct.pack("<BHB4x", 0x40, index, sub)))
    reply = _recv(bus, 0x580 + node, timeout)
    return None if reply is None else bytes(reply.data[4:8])


def _sdo_download(bus: can.BusABC, node: int, index: int, value: int, size: int) -> None:
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    bus.send(can.Message(arbitration_id=0x600 + node, is_extended_id=False,
                         data=struct.pack("<BHB", command, index, 0)
                         + value.to_bytes(size, "little").ljust(4, b"\0")))
    reply = _recv(bus, 0x580 + node, 1.0)
    assert reply is not None and reply.data[0] == 0x60, reply


def _fault(sim: SimProcess, **command: object) -> dict[str, object]:
    reply = sim.control({"cmd": "fault", **command})
    assert reply["ok"], reply
    return reply


# --- process --------------------------------------------------------------------------------
def test_ready_line_names_every_endpoint(sim: SimProcess) -> None:
    r = sim.ready
    assert sim.proc is not None and r["pid"] == sim.proc.pid
    assert (r["time_scale"], r["seed"]) == (10.0, 7)
    assert r["modbus"]["devices"] == {"x": 1, "y": 2}
    assert r["can"]["nodes"] == {"z": 3, "theta": 4} and r["can"]["bitrate"] == 500000
    assert Path(r["can"]["eds"]).is_file()
    for path in (r["modbus"]["rtu"]["port"], r["can"]["slcan"]["port"], r["io"]["port"]):
        assert os.path.exists(path), path
    for ep in (r["modbus"]["tcp"], r["can"]["socketcand"], r["camera"], r["control"]):
        assert ep["host"] == "127.0.0.1"
        with socket.create_connection((ep["host"], ep["port"]), timeout=2.0):
            pass


def test_control_endpoint_replies(sim: SimProcess) -> None:
    status = sim.control({"cmd": "status"})
    assert status["ok"] and set(status["axes"]) == {"x", "y", "z", "theta"}
    assert sim.control({"cmd": "nonsense"})["ok"] is False
    bad = sim.control({"cmd": "fault", "kind": "drive_alarm", "axis": "w"})
    assert bad["ok"] is False and "axis" in bad["error"]


@pytest.mark.parametrize("signum", [
    signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_signal_exits_cleanly_and_removes_its_ptys(signum: int) -> None:
    proc = SimProcess()
    proc.start()
    try:
        pty_dir = Path(proc.ready["io"]["port"]).parent
        port = proc.ready["control"]["port"]
        assert proc.proc is not None
        proc.proc.send_signal(signum)
        assert proc.wait(timeout=10) == 0
    finally:
        proc.stop()
    assert not pty_dir.exists()
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1.0):
        pass


@pytest.mark.parametrize(("text", "key"), [
    ("[axes.x]\nbogus = 1\n", "axes.x.bogus"),
    ("[world.wafer]\nrows = \"many\"\n", "world.wafer.rows"),
])  # more keys in tests/unit/sim/test_config.py
def test_bad_config_names_the_key_and_fails(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    done = subprocess.run([*sim_command(), "--config", str(path)], capture_output=True,
                          text=True, timeout=60, check=False)
    assert done.returncode == 2
    assert done.stdout == ""
    assert key in done.stderr and "Traceback" not in done.stderr


def test_scheduled_fault_from_config_and_truth_file(sim: SimProcess) -> None:
    deadline = time.monotonic() + 5.0
    while not sim.control({"cmd": "status"})["fault_log"]:
        assert time.monotonic() < deadline, "the scheduled fault never applied"
        time.sleep(0.02)
    log = sim.control({"cmd": "status"})["fault_log"]
    assert log[0]["kind"] == "die_missing" and "W1-R00C01" in log[0]["detail"]
    truth = sim.truth()
    assert truth["units"]["length"] == "mm" and truth["units"]["angle"] == "deg"
    assert truth["dies"] and truth["sites"]


# --- faults on the wire ---------------------------------------------------------------------
def test_drive_alarm_on_modbus_and_emcy_on_can(sim: SimProcess) -> None:
    client = _modbus(sim)
    bus = _can(sim)
    try:
        _fault(sim, kind="drive_alarm", axis="x", code=0x30)
        assert _read32(client, 1, M.present_alarm) == 0x30
        assert _read32(client, 1, M.output_status) & az_map.OUTPUT_ALM_A
        _fault(sim, kind="drive_alarm", axis="z", code=0x10)
        emcy = _recv(bus, 0x83, 2.0)
        assert emcy is not None
        code, register, data = struct.unpack("<HB5s", emcy.data)
        assert (code, register, data[0]) == (0x8611, 0x01, 0x10)
        raw = _sdo_upload(bus, 3, 0x6041)
        assert raw is not None and struct.unpack("<H", raw[:2])[0] & 0x4F == 0x08  # FAULT
        client.write_register(M.input_command.address + 1, az_map.INPUT_ALM_RST, device_id=1)
        client.write_register(M.input_command.address + 1, 0, device_id=1)
        assert _read32(client, 1, M.present_alarm) == 0
        _sdo_download(bus, 3, 0x6040, 0x00, 2)
        _sdo_download(bus, 3, 0x6040, 0x80, 2)  # fault reset
        raw = _sdo_upload(bus, 3, 0x6041)
        assert raw is not None and struct.unpack("<H", raw[:2])[0] & 0x4F == 0x40
    finally:
        client.close()
        bus.shutdown()


def test_silent_drive_gives_no_reply_then_recovers(sim: SimProcess) -> None:
    client = _modbus(sim, timeout=0.3)
    bus = _can(sim)
    try:
        _fault(sim, kind="drive_silent", axis="x", seconds=8.0)  # 0.8 s real at 10x
        _fault(sim, kind="drive_silent", axis="theta", seconds=8.0)
        with pytest.raises(ModbusIOException):
            client.read_holding_registers(M.output_status.address, count=2, device_id=1)
        assert _sdo_upload(bus, 4, 0x6041, timeout=0.3) is None
        assert _sdo_upload(bus, 3, 0x6041) is not None  # the other node still answers
        time.sleep(0.8)
        r = client.read_holding_registers(M.output_status.address, count=2, device_id=1)
        assert not r.isError()
        assert _sdo_upload(bus, 4, 0x6041) is not None
    finally:
        client.close()
        bus.shutdown()


def test_modbus_exception_fault(sim: SimProcess) -> None:
    client = _modbus(sim)
    try:
        _fault(sim, kind="modbus_exception", axis="y", code=6, count=2)
        for _ in range(2):
            r = client.read_holding_registers(M.output_status.address, count=2, device_id=2)
            assert r.isError() and r.exception_code == 6
        r = client.read_holding_registers(M.output_status.address, count=2, device_id=2)
        assert not r.isError()
    finally:
        client.close()


def test_can_frame_loss(sim: SimProcess) -> None:
    bus = _can(sim)
    try:
        _fault(sim, kind="can_frame_loss", count=2)
        assert _sdo_upload(bus, 3, 0x1000, timeout=0.3) is None
        got = [_sdo_upload(bus, 3, 0x1000, timeout=0.3) for _ in range(2)]
        assert got.count(None) <= 1  # the second lost frame was request or reply
        assert _sdo_upload(bus, 3, 0x1000) == struct.pack("<I", 0x00020192)
        _fault(sim, kind="can_frame_loss", rate=1.0)
        assert _sdo_upload(bus, 3, 0x1000, timeout=0.3) is None
        _fault(sim, kind="can_frame_loss", rate=0.0)
        assert _sdo_upload(bus, 3, 0x1000) is not None
    finally:
        bus.shutdown()


def test_estop_alarms_all_four_drives(sim: SimProcess) -> None:
    client = _modbus(sim)
    bus = _can(sim)
    try:
        _fault(sim, kind="estop", on=True)
        for device in (1, 2):
            assert _read32(client, device, M.present_alarm) == az_map.ALARM_EMERGENCY_STOP
        codes = {}
        deadline = time.monotonic() + 4.0
        for _ in range(2):
            msg = bus.recv(2.0)
            while msg is not None and msg.arbitration_id not in (0x83, 0x84):
                left = deadline - time.monotonic()
                msg = bus.recv(left) if left > 0 else None
            assert msg is not None, "no EMCY from node 3 or 4 within 4 s"
            codes[msg.arbitration_id] = struct.unpack("<H", msg.data[:2])[0]
        assert codes == {0x83: 0x9000, 0x84: 0x9000}
        for node in (3, 4):
            raw = _sdo_upload(bus, node, 0x6041)
            assert raw is not None and struct.unpack("<H", raw[:2])[0] & 0x4F == 0x08
        status = sim.control({"cmd": "status"})
        assert status["faults"]["estop"] is True
        assert {a["alarm"] for a in status["axes"].values()} == {0x68}
        # held: a reset does not clear it
        client.write_register(M.input_command.address + 1, az_map.INPUT_ALM_RST, device_id=1)
        client.write_register(M.input_command.address + 1, 0, device_id=1)
        assert _read32(client, 1, M.present_alarm) == az_map.ALARM_EMERGENCY_STOP
        _fault(sim, kind="estop", on=False)
        client.write_register(M.input_command.address + 1, az_map.INPUT_ALM_RST, device_id=1)
        client.write_register(M.input_command.address + 1, 0, device_id=1)
        assert _read32(client, 1, M.present_alarm) == 0
    finally:
        client.close()
        bus.shutdown()
        sim.control({"cmd": "fault", "kind": "clear"})


def test_status_is_plain_json(sim: SimProcess) -> None:
    status = sim.control({"cmd": "status"})
    assert json.loads(json.dumps(status)) == status


def test_shutdown_command_exits(sim: SimProcess) -> None:
    """Last in this module: it ends the shared sim process."""
    assert sim.control({"cmd": "shutdown"}) == {"ok": True}
    assert sim.wait(timeout=10) == 0


@pytest.mark.slow
def test_soak_many_moves_and_lossy_can() -> None:
    """Hundreds of direct-data moves land exactly; SDO under 5 % frame loss mostly answers."""
    with SimProcess("--time-scale", "20", "--seed", "3") as proc:
        client = _modbus(proc)
        bus = _can(proc)
        try:
            client.write_register(M.input_command.address + 1, az_map.INPUT_ZHOME, device_id=1)
            client.write_register(M.input_command.address + 1, 0, device_id=1)
            deadline = time.monotonic() + 10.0
            while not _read32(client, 1, M.output_status) & az_map.OUTPUT_HOME_END:
                assert time.monotonic() < deadline
            for i in range(200):
                target = (i * 7919) % 2_900_000
                words: list[int] = []
                for value in (0, 1, target, 4_000_000, 40_000_000, 40_000_000, 1000, 1):
                    words.extend(az_map.split32(value))
                assert not client.write_registers(0x58, words, device_id=1).isError()
                deadline = time.monotonic() + 5.0
                while not _read32(client, 1, M.output_status) & az_map.OUTPUT_IN_POS:
                    assert time.monotonic() < deadline, f"move {i} never in position"
                assert _read32(client, 1, M.feedback_position) == target
            _fault(proc, kind="can_frame_loss", rate=0.05)
            answers = [_sdo_upload(bus, 4, 0x1000, timeout=0.2) for _ in range(300)]
            answered = sum(a is not None for a in answers)
            assert 0.8 * 300 <= answered < 300
        finally:
            client.close()
            bus.shutdown()
