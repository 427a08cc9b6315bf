"""The drives' communication watchdogs of a running ``chipcell-sim``, on the wire, with
independent clients: python-can's socketcand client (raw SDO frames, a heartbeat producer
on its own connection) for the CiA 402 heartbeat consumer, pymodbus for the AZ-style
communication timeout. The sim runs at time scale 10; the watchdogs count wall time, so a
250 ms watchdog trips after 250 ms of real silence (2.5 s of machine time). 250 ms (not less)
so that a client thread starved on a loaded machine does not trip it while it still beats."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from pymodbus.client import ModbusTcpClient

from drivers.protocol import az_map, cia402
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32, split32
from tests.support.simproc import SimProcess

TIME_SCALE = 10.0
WATCHDOG_S = 0.25  # wall
BEAT_S = 0.02  # wall: the master's heartbeat period
MASTER = 0x01  # heartbeat producer node id (the controller)
LATE_S = 0.4  # wall: the most a trip may come after the watchdog time on a loaded machine


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", str(TIME_SCALE)) as proc:
        yield proc


def _motion_log(sim: SimProcess, axis: str, since: float = 0.0) -> list[dict[str, Any]]:
    reply = sim.control({"cmd": "motion_log", "axis": axis, "since": since})
    assert reply["ok"], reply
    events: list[dict[str, Any]] = reply["axes"][axis]
    return events


def _machine_time(sim: SimProcess) -> float:
    return float(sim.control({"cmd": "time"})["t"])


# --- CANopen: heartbeat consumer ------------------------------------------------------------------
class CanMaster:
    """Raw CANopen frames on a socketcand connection: expedited SDO, EMCY collection."""

    def __init__(self, ready: dict[str, Any], node: int) -> None:
        ep = ready["can"]["socketcand"]
        self.bus = can.Bus(interface="socketcand", host=ep["host"], port=ep["port"],
                           channel=ep["channel"], tcp_tune=True)
        self.node = node
        self.emcy: list[tuple[float, bytes]] = []  # (wall time received, data)

    def close(self) -> None:
        self.bus.shutdown()

    def _recv(self, cob_id: int, timeout: float) -> can.Message | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                continue
            if msg.arbitration_id == 0x80 + self.node:
                self.emcy.append((time.monotonic(), bytes(msg.data)))
            if msg.arbitration_id == cob_id:
                return msg
        return None

    def write(self, index: int, sub: int, value: int, size: int) -> None:
        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        self.bus.send(can.Message(arbitration_id=0x600 + self.node, is_extended_id=False,
                                  data=struct.pack("<BHB", command, index, sub)
                                  + value.to_bytes(size, "little", signed=value < 0)
                                  .ljust(4, b"\0")))
        reply = self._recv(0x580 + self.node, 1.0)
        assert reply is not None, f"no SDO reply to the write of {index:#06x}:{sub}"
        assert reply.data[0] == 0x60, f"SDO write {index:#06x}:{sub} aborted: {reply.data!r}"

    def read(self, index: int, sub: int = 0) -> int:
        self.bus.send(can.Message(arbitration_id=0x600 + self.node, is_extended_id=False,
                                  data=struct.pack("<BHB4x", 0x40, index, sub)))
        reply = self._recv(0x580 + self.node, 1.0)
        assert reply is not None and reply.data[0] & 0xE0 == 0x40, reply
        return int.from_bytes(bytes(reply.data[4:8]), "little")

    def statusword(self) -> int:
        return self.read(0x6041) & 0xFFFF

    def wait_statusword(self, mask: int, value: int, timeout: float = 5.0) -> int:
        deadline = time.monotonic() + timeout
        while (sw := self.statusword()) & mask != value:
            if time.monotonic() > deadline:
                raise TimeoutError(f"statusword {sw:#06x} never had {value:#06x} & {mask:#06x}")
            time.sleep(0.005)
        return sw

    def wait_emcy(self, code: int, timeout: float) -> tuple[float, bytes]:
        deadline = time.monotonic() + timeout
        while True:
            for received, data in self.emcy:
                if struct.unpack("<H", data[:2])[0] == code:
                    return received, data
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no EMCY {code:#06x} within {timeout} s")
            self._recv(-1, min(left, 0.05))


class HeartbeatProducer:
    """The master's heartbeat (0x700 + MASTER, NMT state OPERATIONAL) every ``period`` s of
    wall time, on its own socketcand connection; ``last`` is the wall time of the last one."""

    def __init__(self, ready: dict[str, Any], period: float = BEAT_S) -> None:
        ep = ready["can"]["socketcand"]
        self.bus = can.Bus(interface="socketcand", host=ep["host"], port=ep["port"],
                           channel=ep["channel"], tcp_tune=True)
        self.period = period
        self.last = 0.0
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 2.0
        while self.sent == 0:
            assert time.monotonic() < deadline, "the heartbeat thread never sent"
            time.sleep(0.002)

    def _run(self) -> None:
        msg = can.Message(arbitration_id=0x700 + MASTER, is_extended_id=False, data=[0x05])
        while not self._stop.is_set():
            self.bus.send(msg)
            self.last = time.monotonic()
            self.sent += 1
            self._stop.wait(self.period)

    def fall_silent(self) -> float:
        """Stop beating; the wall time of the last heartbeat sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        return self.last

    def close(self) -> None:
        self.fall_silent()
        self.bus.shutdown()


def test_heartbeat_silence_faults_the_drive_with_emcy_0x8130_and_stops_it(
        sim: SimProcess) -> None:
    node = sim.ready["can"]["nodes"]["z"]
    master = CanMaster(sim.ready, node)
    beats = HeartbeatProducer(sim.ready)
    try:
        for cw in (0x06, 0x07, 0x0F):
            master.write(0x6040, 0, cw, 2)
        master.wait_statusword(0x6F, 0x27)
        master.write(0x6060, 0, cia402.MODE_HOMING, 1)
        master.write(0x6040, 0, 0x1F, 2)
        master.wait_statusword(0x1400, 0x1400)
        master.write(0x6040, 0, 0x0F, 2)
        master.write(0x6060, 0, cia402.MODE_PROFILE_POSITION, 1)

        beats.start()
        master.write(0x1016, 1, cia402.consumer_heartbeat(MASTER, round(WATCHDOG_S * 1000)), 4)
        assert master.read(0x1016, 1) == (MASTER << 16) | round(WATCHDOG_S * 1000)
        time.sleep(3 * WATCHDOG_S)  # heartbeats every 20 ms: no trip
        assert master.statusword() & 0x6F == 0x27, "tripped while heartbeats came"

        t0 = _machine_time(sim)
        master.write(0x6081, 0, 10_000, 4)  # 1 mm/s: 10 s of machine time to -10 mm
        master.write(0x607A, 0, -100_000, 4)
        master.write(0x6040, 0, 0x3F, 2)
        master.write(0x6040, 0, 0x0F, 2)
        last = beats.fall_silent()
        received, data = master.wait_emcy(cia402.EMCY_HEARTBEAT, timeout=2.0)
        late = received - last
        assert WATCHDOG_S <= late <= WATCHDOG_S + LATE_S, f"EMCY {late * 1000:.0f} ms after " \
                                                         "the last heartbeat"
        code, register, alarm = struct.unpack("<HBB", data[:4])
        assert (code, register, alarm) == (0x8130, 0x01, 0x85)
        assert master.statusword() & 0x4F == 0x08  # FAULT
        assert master.read(0x603F) & 0xFFFF == 0x8130

        time.sleep(0.05)  # 0.5 s machine: a 1 mm/s axis at 4000 mm/s^2 stops in 0.25 ms
        log = _motion_log(sim, "z", since=t0)
        moves = [e for e in log if e["event"] == "move"]
        stops = [e for e in log if e["event"] == "stop"]
        assert moves and moves[-1]["target"] == pytest.approx(-10.0)
        assert [s["kind"] for s in stops] == ["watchdog"], log
        stop, rest = stops[0], log[-1]
        assert stop["velocity"] == pytest.approx(-1.0)  # stopped mid-move
        assert rest["event"] == "rest" and -10.0 < rest["position"] < 0.0
        assert rest["t"] - stop["t"] == pytest.approx(1.0 / 4000.0, abs=1e-6)
        # counted in wall time: the trip comes ~2.5 s of machine time (0.25 s wall) after
        # the last heartbeat (at most one period before the move began), not 0.25 s
        assert stop["t"] - moves[-1]["t"] >= (WATCHDOG_S - BEAT_S) * TIME_SCALE * 0.9

        master.write(0x6040, 0, 0x00, 2)
        master.write(0x6040, 0, 0x80, 2)  # fault reset while still silent: refused
        assert master.statusword() & 0x4F == 0x08
        beats.start()
        time.sleep(0.05)
        master.write(0x6040, 0, 0x00, 2)
        master.write(0x6040, 0, 0x80, 2)
        assert master.statusword() & 0x4F == 0x40  # switch on disabled
        master.wait_emcy(0x0000, timeout=1.0)  # error reset
        master.write(0x1016, 1, 0, 4)  # off
        beats.fall_silent()
        time.sleep(3 * WATCHDOG_S)
        assert master.statusword() & 0x4F == 0x40
    finally:
        beats.close()
        master.close()


# --- Modbus: communication timeout -------------------------------------------------------------
def _modbus(sim: SimProcess) -> ModbusTcpClient:
    ep = sim.ready["modbus"]["tcp"]
    client = ModbusTcpClient(ep["host"], port=ep["port"], timeout=2.0, retries=0)
    if not client.connect():
        raise ConnectionError("Modbus TCP connect failed")
    return client


def _read32(client: ModbusTcpClient, device: int, reg: az_map.Register) -> int:
    r = client.read_holding_registers(reg.address, count=2, device_id=device)
    assert not r.isError(), r
    return join32(r.registers[0], r.registers[1], reg.signed)


def _write32(client: ModbusTcpClient, device: int, reg: az_map.Register, value: int) -> None:
    r = client.write_registers(reg.address, list(split32(value, reg.signed)), device_id=device)
    assert not r.isError(), r


def _pulse(client: ModbusTcpClient, device: int, bit: int) -> None:
    for value in (bit, 0):
        r = client.write_register(M.input_command.address + 1, value, device_id=device)
        assert not r.isError(), r


def _direct_data(target_mm: float, speed_mm_s: float) -> list[int]:
    words: list[int] = []
    for value in (0, az_map.OPERATION_ABSOLUTE, round(target_mm * 10000),
                  round(speed_mm_s * 10000), 20_000_000, 20_000_000, 1000, 1):
        words.extend(split32(value))
    return words


def test_modbus_silence_alarms_0x85_and_stops_the_axis(sim: SimProcess) -> None:
    device = sim.ready["modbus"]["devices"]["x"]
    client = _modbus(sim)
    try:
        _pulse(client, device, az_map.INPUT_ZHOME)
        deadline = time.monotonic() + 5.0
        while not _read32(client, device, M.output_status) & az_map.OUTPUT_HOME_END:
            assert time.monotonic() < deadline, "x never homed"
            time.sleep(0.01)
        _write32(client, device, M.comm_timeout, round(WATCHDOG_S * 1000))
        assert _read32(client, device, M.comm_timeout) == round(WATCHDOG_S * 1000)
        for _ in range(25):  # a request every 20 ms: no alarm
            assert _read32(client, device, M.present_alarm) == 0
            time.sleep(0.02)

        t0 = _machine_time(sim)
        r = client.write_registers(M.operation_data_number.address, _direct_data(290.0, 10.0),
                                   device_id=device)  # 29 s of machine time
        assert not r.isError(), r
        last = time.monotonic()  # the master falls silent after this request
        time.sleep(WATCHDOG_S + LATE_S)
        silent_for = time.monotonic() - last
        assert _read32(client, device, M.present_alarm) == az_map.ALARM_COMM_TIMEOUT
        status = _read32(client, device, M.output_status)
        assert status & az_map.OUTPUT_ALM_A and not status & az_map.OUTPUT_MOVE
        assert not status & az_map.OUTPUT_READY
        assert _read32(client, device, M.feedback_speed) == 0

        log = _motion_log(sim, "x", since=t0)
        assert [e["event"] for e in log] == ["move", "stop", "rest"], log
        move, stop, rest = log
        assert stop["kind"] == "watchdog" and stop["velocity"] == pytest.approx(10.0)
        assert 0.0 < rest["t"] - stop["t"] <= 10.0 / 8000.0 + 1e-6  # quick-stop decel
        # wall-time watchdog: ~2.5 s of machine time after the last request at 10x
        elapsed = stop["t"] - move["t"]
        assert WATCHDOG_S * TIME_SCALE * 0.9 <= elapsed <= silent_for * TIME_SCALE, elapsed

        refused = client.write_registers(M.operation_data_number.address,
                                         _direct_data(100.0, 100.0), device_id=device)
        assert refused.isError() and refused.exception_code == az_map.EXC_DEVICE_FAILURE
        _pulse(client, device, az_map.INPUT_ALM_RST)
        assert _read32(client, device, M.present_alarm) == 0
        assert _read32(client, device, M.output_status) & az_map.OUTPUT_READY
        _write32(client, device, M.comm_timeout, 0)  # off: silence is fine now
        time.sleep(3 * WATCHDOG_S)
        assert _read32(client, device, M.present_alarm) == 0
    finally:
        client.close()


def test_motion_log_over_the_control_endpoint(sim: SimProcess) -> None:
    reply = sim.control({"cmd": "motion_log"})
    assert reply["ok"] and set(reply["axes"]) == {"x", "y", "z", "theta"}
    assert reply["time"] > 0.0
    later = sim.control({"cmd": "motion_log", "since": reply["time"] + 1e6})
    assert later["ok"] and all(events == [] for events in later["axes"].values())
    for bad in ({"axis": "q"}, {"since": "now"}, {"axes": ["x"]}):
        refused = sim.control({"cmd": "motion_log", **bad})
        assert refused["ok"] is False and "motion_log" in refused["error"], refused
