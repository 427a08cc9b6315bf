"""IO board driver: exact request bytes, checksum checks, bounded retries, typed errors.

Golden lines follow the protocol doc in drivers/protocol/ioboard.py: ``<body>*<CC>\\n`` with CC
the CRC-8 (poly 0x07, init 0) of the body; the doc's own example is ``7 SET VAC 1*11``.
The CRC here is a separate table-free implementation, not the codec's.
"""

from __future__ import annotations

import pytest

from drivers.errors import CommunicationTimeout, IoBoardError, ProtocolError
from drivers.ioboard import IoBoard
from tests.unit.drivers.fakes import ScriptedSerial


def crc8_reference(data: bytes) -> int:
    """CRC-8/SMBus computed bit by bit over the message polynomial (independent check)."""
    value = int.from_bytes(data + b"\x00", "big") if data else 0
    bits = 8 * (len(data) + 1)
    poly = 0x107
    for shift in range(bits - 9, -1, -1):
        if value >> (shift + 8) & 1:
            value ^= poly << shift
    return value & 0xFF


def line(body: str) -> bytes:
    return f"{body}*{crc8_reference(body.encode()):02X}\n".encode()


def test_reference_crc_matches_the_documented_example() -> None:
    assert line("7 SET VAC 1") == b"7 SET VAC 1*11\n"
    assert line("7 OK VAC=1") == b"7 OK VAC=1*EC\n"


def test_set_vacuum_sends_golden_bytes() -> None:
    port = ScriptedSerial([line("1 OK VAC=1"), line("2 OK VAC=0")])
    board = IoBoard(port)
    board.set_vacuum(True)
    board.set_vacuum(False)
    assert port.written == [line("1 SET VAC 1"), line("2 SET VAC 0")]


def test_reads_and_lights_golden_bytes() -> None:
    port = ScriptedSerial([line("1 OK VAC_KPA=61.5"), line("2 OK LIGHT_BOT=200"),
                           line("3 OK ESTOP=0"), line("4 OK CHIPCELL-IO 1")])
    board = IoBoard(port)
    assert board.vacuum_kpa() == pytest.approx(61.5)
    board.set_light("bottom", 200)
    assert board.estop() is False
    assert board.ping() == "CHIPCELL-IO 1"
    assert port.written == [line("1 GET VAC_KPA"), line("2 SET LIGHT_BOT 200"),
                            line("3 GET ESTOP"), line("4 PING")]


def test_status_decodes_every_field() -> None:
    body = ("1 OK VAC=1 BLOW=0 LIGHT_TOP=10 LIGHT_BOT=20 INDEX=0 VAC_KPA=60.2 "
            "SUPPLY_KPA=80.0 ESTOP=0 DOOR=1 INDEX_DONE=1")
    board = IoBoard(ScriptedSerial([line(body)]))
    s = board.status()
    assert (s.vacuum, s.blow, s.light_top, s.light_bottom, s.index) == (True, False, 10, 20,
                                                                         False)
    assert (s.vacuum_kpa, s.supply_kpa, s.estop, s.door_open, s.index_done) == (
        pytest.approx(60.2), pytest.approx(80.0), False, True, True)


def test_bad_checksum_reply_is_retried_with_a_new_seq() -> None:
    corrupt = b"1 OK VAC=1*00\n"
    port = ScriptedSerial([corrupt, line("2 OK VAC=1")])
    IoBoard(port).set_vacuum(True)
    assert port.written == [line("1 SET VAC 1"), line("2 SET VAC 1")]


def test_bad_checksum_every_time_raises_ioboard_error_after_retries() -> None:
    port = ScriptedSerial([b"1 OK VAC=1*00\n", b"2 OK VAC=1*00\n", b"3 OK VAC=1*00\n",
                           b"4 OK VAC=1*00\n"])
    with pytest.raises(IoBoardError) as info:
        IoBoard(port, retries=2).set_vacuum(True)
    assert info.value.code == "E01"
    assert len(port.written) == 3


def test_missing_reply_raises_communication_timeout_after_retries() -> None:
    port = ScriptedSerial([None, None, None])
    with pytest.raises(CommunicationTimeout) as info:
        IoBoard(port, retries=2).vacuum_kpa()
    assert isinstance(info.value, TimeoutError) and info.value.part == "io"
    assert len(port.written) == 3


def test_stale_reply_is_skipped() -> None:
    port = ScriptedSerial([None, line("1 OK DOOR=0") + line("2 OK DOOR=1")])
    assert IoBoard(port).door_open() is True


def test_interlock_err_is_raised_at_once_with_its_code() -> None:
    port = ScriptedSerial([line("1 ERR E06 door open")])
    with pytest.raises(IoBoardError) as info:
        IoBoard(port).start_index()
    assert info.value.code == "E06" and "door open" in str(info.value)
    assert len(port.written) == 1


def test_board_reporting_our_bad_checksum_is_retried() -> None:
    port = ScriptedSerial([line("- ERR E01 bad checksum"), line("2 OK BLOW=1")])
    IoBoard(port).set_blow(True)
    assert len(port.written) == 2


def test_wrong_echo_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        IoBoard(ScriptedSerial([line("1 OK VAC=0")])).set_vacuum(True)


def test_bad_arguments_are_value_errors_and_send_nothing() -> None:
    port = ScriptedSerial([])
    board = IoBoard(port)
    with pytest.raises(ValueError):
        board.set_light("side", 10)
    with pytest.raises(ValueError):
        board.set_light("top", 256)
    assert port.written == []
    board.close()
    assert port.closed
    with pytest.raises(CommunicationTimeout):
        board.ping()


def test_temperature_and_wafer_magazine_golden_bytes() -> None:
    port = ScriptedSerial([line("1 OK TEMP_C=23.47"), line("2 OK WAFER=3"),
                           line("3 OK WAFER_DONE=0"), line("4 OK WAFER=3"),
                           line("5 OK WAFER=0")])
    board = IoBoard(port)
    assert board.temperature_c() == pytest.approx(23.47)
    board.load_wafer(3)
    assert board.wafer_done() is False
    assert board.wafer_slot() == 3
    board.unload_wafer()
    assert port.written == [line("1 GET TEMP_C"), line("2 SET WAFER 3"),
                            line("3 GET WAFER_DONE"), line("4 GET WAFER"),
                            line("5 SET WAFER 0")]


def test_wafer_slot_out_of_range_sends_nothing_and_board_refusal_is_typed() -> None:
    port = ScriptedSerial([line("1 ERR E06 WAFER refused: nozzle down"),
                           line("2 OK TEMP_C=warm")])
    board = IoBoard(port)
    for bad in (0, 100, True, 2.0):
        with pytest.raises(ValueError, match="wafer slot"):
            board.load_wafer(bad)  # type: ignore[arg-type]
    assert port.written == []
    with pytest.raises(IoBoardError) as err:
        board.load_wafer(2)
    assert err.value.code == "E06"
    with pytest.raises(ProtocolError, match="TEMP_C"):
        board.temperature_c()
