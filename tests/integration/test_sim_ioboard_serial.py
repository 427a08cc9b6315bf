"""A plain pyserial client talks to the running sim's IO board over its pty (line protocol of
drivers/protocol/ioboard.py, written out by hand here), with faults from the control endpoint."""

from __future__ import annotations

import time

import serial

from tests.support.simproc import SimProcess


def _crc8(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _line(body: str) -> bytes:
    return f"{body}*{_crc8(body.encode()):02X}\n".encode()


def _ask(port: serial.Serial, body: str) -> str:
    port.write(_line(body))
    reply = port.readline().decode("ascii")
    text, _, check = reply.rstrip("\n").rpartition("*")
    assert int(check, 16) == _crc8(text.encode()), reply
    return text


def _value(port: serial.Serial, seq: int, name: str) -> str:
    reply = _ask(port, f"{seq} GET {name}")
    assert reply.startswith(f"{seq} OK {name}="), reply
    return reply.split("=", 1)[1]


def test_pyserial_client_on_the_io_board() -> None:
    with SimProcess("--time-scale", "10", "--seed", "3", truth=True) as sim:
        io = sim.ready["io"]
        with serial.Serial(io["port"], io["baudrate"], timeout=3.0) as port:
            assert _ask(port, "1 PING") == "1 OK CHIPCELL-IO 1"
            assert _ask(port, "2 SET LIGHT_TOP 120") == "2 OK LIGHT_TOP=120"
            assert _ask(port, "3 SET VAC 1") == "3 OK VAC=1"
            time.sleep(0.1)  # 1 s machine time: the open-nozzle level is reached
            assert 12.0 < float(_value(port, 4, "VAC_KPA")) < 18.0
            assert 75.0 < float(_value(port, 5, "SUPPLY_KPA")) < 85.0
            assert _ask(port, "6 SET VAC 0") == "6 OK VAC=0"

            # garbage never goes unanswered
            port.write(b"no checksum here\n")
            assert port.readline().startswith(b"- ERR E05")
            port.write(b"7 GET VAC*00\n")
            assert port.readline().startswith(b"7 ERR E01")
            assert _ask(port, "8 FROB").startswith("8 ERR E02")

            # inputs follow the control endpoint's faults
            assert sim.control({"cmd": "fault", "kind": "estop", "on": True})["ok"]
            assert _value(port, 9, "ESTOP") == "1"
            assert sim.control({"cmd": "fault", "kind": "door", "open": True})["ok"]
            assert _ask(port, "10 SET INDEX 1").startswith("10 ERR E06")
            assert sim.control({"cmd": "fault", "kind": "clear"})["ok"]
            assert _value(port, 11, "DOOR") == "0"
            assert sim.control({"cmd": "fault", "kind": "vacuum_supply", "kpa": 25.0})["ok"]
            assert 20.0 < float(_value(port, 12, "SUPPLY_KPA")) < 30.0

            # substrate index: done after ~1.5 s machine time (0.15 s real at 10x)
            assert _ask(port, "13 SET INDEX 1") == "13 OK INDEX=1"
            assert _value(port, 14, "INDEX_DONE") == "0"
            deadline = time.monotonic() + 5.0
            while _value(port, 15, "INDEX_DONE") != "1":
                assert time.monotonic() < deadline, "index never finished"
                time.sleep(0.02)
        truth = sim.truth()
        assert any(s["strip"] == 2 and s["present"] for s in truth["sites"])
        assert {f["kind"] for f in truth["faults"]} >= {"estop", "door", "vacuum_supply"}
