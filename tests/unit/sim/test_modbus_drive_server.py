"""The Modbus servers (TCP and RTU over a pty) in front of the drive logic."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusIOException
from pymodbus.framer import FramerType

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32, split32
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.modbus_drive import AzDrive
from sim.modbus_server import ModbusDriveServer
from sim.motion import Axis, AxisConfig


@pytest.fixture
def server() -> Iterator[tuple[ModbusDriveServer, FaultBoard, ManualClock]]:
    clock = ManualClock()
    faults = FaultBoard(clock=clock.now)
    drives = {
        1: AzDrive(Axis(AxisConfig(name="x", start=0.0), clock), faults, "x", 10000.0),
        2: AzDrive(Axis(AxisConfig(name="y", soft_max=200.0, hard_max=202.0, start=0.0),
                        clock), faults, "y", 10000.0),
    }
    srv = ModbusDriveServer(drives)
    srv.start()
    try:
        yield srv, faults, clock
    finally:
        srv.close()


def test_tcp_and_rtu_share_one_drive(server: tuple[ModbusDriveServer, FaultBoard,
                                                   ManualClock]) -> None:
    srv, _, clock = server
    tcp = ModbusTcpClient("127.0.0.1", port=srv.tcp_port, timeout=1.0, retries=0)
    rtu = ModbusSerialClient(srv.rtu_path, framer=FramerType.RTU, baudrate=115200,
                             timeout=1.0, retries=0)
    try:
        assert tcp.connect() and rtu.connect()
        words: list[int] = []
        for value in (0, 1, 100_000, 200_000, 2_000_000, 2_000_000, 1000, 1):
            words.extend(split32(value))
        reply = tcp.write_registers(M.operation_data_number.address, words, device_id=2)
        assert not reply.isError()
        clock.advance(5.0)
        r = rtu.read_holding_registers(M.feedback_position.address, count=2, device_id=2)
        assert not r.isError()
        assert join32(r.registers[0], r.registers[1]) == 100_000
        r = rtu.read_holding_registers(M.feedback_position.address, count=2, device_id=1)
        assert join32(r.registers[0], r.registers[1]) == 0
    finally:
        tcp.close()
        rtu.close()


def test_exceptions_and_silence_on_the_wire(server: tuple[ModbusDriveServer, FaultBoard,
                                                          ManualClock]) -> None:
    srv, faults, _ = server
    tcp = ModbusTcpClient("127.0.0.1", port=srv.tcp_port, timeout=0.3, retries=0)
    try:
        assert tcp.connect()
        r = tcp.read_holding_registers(0x0070, count=2, device_id=1)
        assert r.isError() and r.exception_code == az_map.EXC_ILLEGAL_ADDRESS
        r = tcp.write_register(M.output_status.address + 1, 1, device_id=1)
        assert r.isError() and r.exception_code == az_map.EXC_ILLEGAL_ADDRESS
        faults.apply({"kind": "modbus_exception", "axis": "x", "code": 4, "count": 1})
        r = tcp.write_register(M.input_command.address + 1, 0, device_id=1)
        assert r.isError() and r.exception_code == 4
        r = tcp.write_register(M.input_command.address + 1, 0, device_id=1)
        assert not r.isError() and r.registers == [0]
        with pytest.raises(ModbusIOException):
            tcp.read_holding_registers(M.output_status.address, count=2, device_id=7)
        faults.apply({"kind": "drive_silent", "axis": "y", "seconds": 10.0})
        with pytest.raises(ModbusIOException):
            tcp.read_holding_registers(M.output_status.address, count=2, device_id=2)
        r = tcp.read_holding_registers(M.output_status.address, count=2, device_id=1)
        assert not r.isError() and r.registers[1] & az_map.OUTPUT_READY
    finally:
        tcp.close()
