"""Exact bytes of the Modbus TCP requests the Modbus axis sends, against golden frames written
by hand from the register map documented in drivers/protocol/az_map.py (AZ direct data
operation: 0x0058 op data no, 0x005A type, 0x005C target, 0x005E speed, 0x0060 accel, 0x0062
decel, 0x0064 current, 0x0066 trigger; 32-bit values upper word first)."""

from __future__ import annotations

import struct

import pytest

from drivers.errors import CommunicationTimeout, ModbusExceptionError
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import ModbusLink
from tests.unit.drivers.fakes import peer, standard_answer

# MBAP after the transaction id: protocol 0000, length, unit id; then the PDU.
GOLDEN_MOVE_X = bytes.fromhex(
    "0000 0027 01"                      # protocol id, 39 bytes follow, unit 1
    "10 0058 0010 20"                   # FC16, start 0x0058, 16 registers, 32 bytes
    "0000 0000"                         # operation data number 0
    "0000 0001"                         # operation type 1 = absolute
    "0012 D687"                         # target 1 234 567 steps (123.4567 mm)
    "0007 A120"                         # speed 500 000 Hz (50 mm/s)
    "0098 9680"                         # acceleration 10 000 000 Hz/s (1000 mm/s^2)
    "0098 9680"                         # deceleration, same
    "0000 03E8"                         # operating current 1000 (100 %)
    "0000 0001"                         # trigger 1 = apply and start
)
GOLDEN_MOVE_Y_NEGATIVE = bytes.fromhex(
    "0000 0027 02"
    "10 0058 0010 20"
    "0000 0000 0000 0001"
    "FFFF EC78"                         # target -5000 steps (-0.5 mm), two's complement
    "0000 2710"                         # speed 10 000 Hz (1 mm/s)
    "0001 86A0"                         # acceleration 100 000 Hz/s (10 mm/s^2)
    "0001 86A0"
    "0000 01F4"                         # operating current 500 (50 %)
    "0000 0001"
)
GOLDEN_READ_STATUS = bytes.fromhex("0000 0006 01 03 007C 0006")  # input cmd .. present alarm
GOLDEN_READ_POSITION = bytes.fromhex("0000 0006 01 03 00CC 0002")  # feedback position
GOLDEN_ENABLE = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0000")
GOLDEN_ZHOME_ON = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0010")
GOLDEN_ALM_RST_ON = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0080")
GOLDEN_STOP_ON = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0020")
GOLDEN_FREE = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0040")


def make_axis(port: int, device_id: int = 1, current: int = 1000) -> tuple[ModbusAxis, ModbusLink]:
    link = ModbusLink.tcp("127.0.0.1", port, timeout=0.5, retries=1)
    axis = ModbusAxis("x" if device_id == 1 else "y", link, device_id, unit="mm", scale=10000,
                      default_velocity=50.0, default_accel=1000.0, operating_current=current)
    return axis, link


def bodies(frames: list[bytes]) -> list[bytes]:
    """Frames without their 2-byte transaction id."""
    return [f[2:] for f in frames]


def test_move_is_one_direct_data_write_with_golden_bytes() -> None:
    with peer(standard_answer({})) as server:
        axis, link = make_axis(server.port)
        try:
            axis.move_to(123.4567, velocity=50.0, accel=1000.0)
        finally:
            link.close()
    assert bodies(server.frames) == [GOLDEN_MOVE_X]


def test_negative_target_other_drive_and_current_golden_bytes() -> None:
    with peer(standard_answer({})) as server:
        axis, link = make_axis(server.port, device_id=2, current=500)
        try:
            axis.move_to(-0.5, velocity=1.0, accel=10.0)
        finally:
            link.close()
    assert bodies(server.frames) == [GOLDEN_MOVE_Y_NEGATIVE]


def test_transaction_ids_increase() -> None:
    with peer(standard_answer({})) as server:
        axis, link = make_axis(server.port)
        try:
            axis.move_to(1.0)
            axis.move_to(2.0)
        finally:
            link.close()
    tids = [struct.unpack(">H", f[:2])[0] for f in server.frames]
    assert len(tids) == 2 and tids[1] > tids[0]


def test_status_read_golden_bytes_and_decoding() -> None:
    # input_command 0 (energised); output_status HOME-END|READY|IN-POS; alarm 0; position -2
    image = {0x7C: 0, 0x7D: 0, 0x7E: 0, 0x7F: (1 << 4) | (1 << 5) | (1 << 14), 0x80: 0,
             0x81: 0, 0xCC: 0xFFFF, 0xCD: 0xFFFE}
    with peer(standard_answer(image)) as server:
        axis, link = make_axis(server.port)
        try:
            status = axis.status
        finally:
            link.close()
    assert bodies(server.frames) == [GOLDEN_READ_STATUS, GOLDEN_READ_POSITION]
    assert status.enabled and status.homed and status.in_position and not status.moving
    assert status.alarm_code == 0
    assert status.position == pytest.approx(-0.0002)


def test_command_pulses_golden_bytes() -> None:
    with peer(standard_answer({})) as server:
        axis, link = make_axis(server.port)
        try:
            axis.enable()
            axis.reset_alarm()
            axis.stop()
            axis.disable()
        finally:
            link.close()
    assert bodies(server.frames) == [GOLDEN_ENABLE, GOLDEN_ALM_RST_ON, GOLDEN_ENABLE,
                                     GOLDEN_STOP_ON, GOLDEN_ENABLE, GOLDEN_FREE]


def test_homing_pulses_zhome_then_polls_until_home_end() -> None:
    image = {0x7F: (1 << 4) | (1 << 5) | (1 << 14)}
    with peer(standard_answer(image)) as server:
        axis, link = make_axis(server.port)
        try:
            axis.home(timeout=1.0)
        finally:
            link.close()
    sent = bodies(server.frames)
    assert sent[:2] == [GOLDEN_ZHOME_ON, GOLDEN_ENABLE]
    polls = sent[2:]
    assert polls and len(polls) % 2 == 0
    assert polls == [GOLDEN_READ_STATUS, GOLDEN_READ_POSITION] * (len(polls) // 2)


def test_exception_reply_names_register_and_drive() -> None:
    def answer(frame: bytes) -> bytes:
        return bytes([frame[7] | 0x80, 0x03])

    with peer(answer) as server:
        axis, link = make_axis(server.port)
        try:
            with pytest.raises(ModbusExceptionError) as info:
                axis.enable()
        finally:
            link.close()
    err = info.value
    assert err.code == 3 and err.part == "x"
    assert err.register == "input_command@0x007C"
    assert "input_command@0x007C" in str(err) and "illegal data value" in str(err)
    assert len(server.frames) == 1, "an exception reply is not retried"


def test_silent_drive_times_out_after_retries_then_recovers() -> None:
    silent = {"on": True}

    def answer(frame: bytes) -> bytes | None:
        if silent["on"]:
            return None
        return standard_answer({})(frame)

    with peer(answer) as server:
        link = ModbusLink.tcp("127.0.0.1", server.port, timeout=0.05, retries=2)
        axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                          default_accel=1000.0)
        try:
            with pytest.raises(CommunicationTimeout) as info:
                axis.enable()
            assert info.value.part == "x"
            assert len(server.frames) == 3
            assert link.connect_count == 3, "each failed try drops and reopens the link"
            silent["on"] = False
            axis.enable()
        finally:
            link.close()
    assert bodies(server.frames)[-1] == GOLDEN_ENABLE


def test_unreachable_link_is_a_communication_timeout() -> None:
    with peer(standard_answer({})) as server:
        port = server.port
    link = ModbusLink.tcp("127.0.0.1", port, timeout=0.05, retries=1)
    try:
        with pytest.raises(CommunicationTimeout, match="cannot open"):
            link.read_registers(1, 0x7C, 6, "status", "x")
    finally:
        link.close()


def test_dropped_link_is_reopened_on_the_next_request() -> None:
    with peer(standard_answer({})) as server:
        axis, link = make_axis(server.port)
        try:
            axis.enable()
            server.drop_connections()
            axis.enable()  # the first try finds the link dead, the retry reconnects
            axis.enable()
        finally:
            link.close()
    assert link.connect_count == 2
    assert bodies(server.frames) == [GOLDEN_ENABLE] * 3
