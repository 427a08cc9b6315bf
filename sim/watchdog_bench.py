"""Measure how late the sim's communication watchdogs trip, on the wire, in this process.

``python -m sim.watchdog_bench [--trials 10] [--time-scale 10] [--timeout-ms 100]``

Starts the simulated machine in-process and, through its real endpoints, repeats:

- CANopen (socketcand client): heartbeats of node 1 every 20 ms, 0x1016:01 = the time, a
  slow Z move, then silence; the delay is from the last heartbeat sent to the EMCY 0x8130
  received (wall);
- Modbus TCP (pymodbus): ``comm_timeout`` = the time, a slow X move, then silence; the delay
  is from the last request to the watchdog stop in the motion log (machine time / scale).

Prints one JSON object: per bus the delays minus the watchdog time (wall ms: median, max)
and the standstill after the stop (machine ms). Exit 2 for bad options, 1 if a trial fails.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import sys
import threading
import time
from typing import Any

import can
from pymodbus.client import ModbusTcpClient

from drivers.protocol import az_map, cia402
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import split32
from sim.config import load_config
from sim.main import Machine

MASTER = 1


class BenchError(RuntimeError):
    """A trial did not see what it waited for within its time limit."""


def _bus(ready: dict[str, Any]) -> can.BusABC:
    ep = ready["can"]["socketcand"]
    return can.Bus(interface="socketcand", host=ep["host"], port=ep["port"],
                   channel=ep["channel"], tcp_tune=True)


def _sdo_write(bus: can.BusABC, node: int, index: int, sub: int, value: int, size: int) -> None:
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    data = struct.pack("<BHB", command, index, sub) + value.to_bytes(
        size, "little", signed=value < 0).ljust(4, b"\0")
    bus.send(can.Message(arbitration_id=0x600 + node, is_extended_id=False, data=data))
    deadline = time.monotonic() + 1.0
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and msg.arbitration_id == 0x580 + node:
            if msg.data[0] != 0x60:
                raise BenchError(f"SDO write {index:#06x}:{sub} aborted")
            return
    raise BenchError(f"no SDO reply to {index:#06x}:{sub}")


def _heartbeats(bus: can.BusABC, stop: threading.Event, last: list[float]) -> None:
    msg = can.Message(arbitration_id=0x700 + MASTER, is_extended_id=False, data=[0x05])
    while not stop.is_set():
        bus.send(msg)
        last[0] = time.monotonic()
        stop.wait(0.02)


def _can_trials(machine: Machine, trials: int, timeout_ms: int) -> dict[str, list[float]]:
    node = machine.ready["can"]["nodes"]["z"]
    bus, beat_bus = _bus(machine.ready), _bus(machine.ready)
    late: list[float] = []
    standstill: list[float] = []
    try:
        for _ in range(trials):
            stop, last = threading.Event(), [0.0]
            beater = threading.Thread(target=_heartbeats, args=(beat_bus, stop, last),
                                      daemon=True)
            beater.start()
            time.sleep(0.05)
            for cw in (0x00, 0x80, 0x06, 0x07, 0x0F):  # fault reset, then enable
                _sdo_write(bus, node, 0x6040, 0, cw, 2)
            _sdo_write(bus, node, 0x1016, 1, cia402.consumer_heartbeat(MASTER, timeout_ms), 4)
            _sdo_write(bus, node, 0x6081, 0, 10_000, 4)  # 1 mm/s
            far = -90_000 if machine.axes["z"].position(machine.clock.now()) > -5.0 else -10_000
            _sdo_write(bus, node, 0x607A, 0, far, 4)  # >= 4 mm away: still moving at the trip
            _sdo_write(bus, node, 0x6040, 0, 0x3F, 2)
            _sdo_write(bus, node, 0x6040, 0, 0x0F, 2)
            time.sleep(0.1)
            since = machine.clock.now()
            stop.set()
            beater.join(timeout=2.0)
            deadline = time.monotonic() + 2.0 + timeout_ms / 1000.0
            while True:
                msg = bus.recv(max(0.0, deadline - time.monotonic()))
                if msg is None:
                    raise BenchError("no EMCY 0x8130 after the heartbeats stopped")
                if msg.arbitration_id == 0x80 + node and \
                        struct.unpack("<H", bytes(msg.data[:2]))[0] == cia402.EMCY_HEARTBEAT:
                    late.append((time.monotonic() - last[0]) * 1000.0 - timeout_ms)
                    break
            standstill.append(_standstill_ms(machine, "z", since))
            stop = threading.Event()
            beater = threading.Thread(target=_heartbeats, args=(beat_bus, stop, last),
                                      daemon=True)
            beater.start()
            time.sleep(0.05)
            _sdo_write(bus, node, 0x6040, 0, 0x00, 2)
            _sdo_write(bus, node, 0x6040, 0, 0x80, 2)
            _sdo_write(bus, node, 0x1016, 1, 0, 4)
            stop.set()
            beater.join(timeout=2.0)
    finally:
        bus.shutdown()
        beat_bus.shutdown()
    return {"late_ms": late, "standstill_ms": standstill}


def _standstill_ms(machine: Machine, axis: str, since: float) -> float:
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        log = machine.axes[axis].motion_log(since)
        stops = [e for e in log if e["event"] == "stop" and e["kind"] == "watchdog"]
        rests = [e for e in log if e["event"] == "rest"]
        if stops and rests:
            return float(rests[-1]["t"] - stops[0]["t"]) * 1000.0
        time.sleep(0.01)
    raise BenchError(f"axis {axis}: no watchdog stop and rest in the motion log")


def _modbus_trials(machine: Machine, trials: int, timeout_ms: int) -> dict[str, list[float]]:
    ep = machine.ready["modbus"]["tcp"]
    device = machine.ready["modbus"]["devices"]["x"]
    client = ModbusTcpClient(ep["host"], port=ep["port"], timeout=2.0, retries=0)
    if not client.connect():
        raise BenchError("Modbus TCP connect failed")
    scale = machine.clock.time_scale
    late: list[float] = []
    standstill: list[float] = []
    try:
        for _ in range(trials):
            for value in (az_map.INPUT_ALM_RST, 0):
                client.write_register(M.input_command.address + 1, value, device_id=device)
            client.write_registers(M.comm_timeout.address, list(split32(timeout_ms, False)),
                                   device_id=device)
            words: list[int] = []
            x = machine.axes["x"].drive_position(machine.clock.now())
            far = -1_200_000 if x > 0 else 1_200_000  # 120 mm from the power-up point
            for value in (0, az_map.OPERATION_ABSOLUTE, far, 100_000, 20_000_000, 20_000_000,
                          1000, 1):
                words.extend(split32(value))
            since = machine.clock.now()
            reply = client.write_registers(M.operation_data_number.address, words,
                                           device_id=device)
            t_last = machine.clock.now()  # just after the last request was served
            if reply.isError():
                raise BenchError(f"move refused: {reply}")
            time.sleep(timeout_ms / 1000.0 + 0.3)
            log = machine.axes["x"].motion_log(since)
            stops = [e for e in log if e["event"] == "stop" and e["kind"] == "watchdog"]
            if not stops:
                raise BenchError("x: no watchdog stop after the requests stopped")
            late.append((stops[0]["t"] - t_last) / scale * 1000.0 - timeout_ms)
            standstill.append(_standstill_ms(machine, "x", since))
        client.write_registers(M.comm_timeout.address, [0, 0], device_id=device)
        for value in (az_map.INPUT_ALM_RST, 0):
            client.write_register(M.input_command.address + 1, value, device_id=device)
    finally:
        client.close()
    return {"late_ms": late, "standstill_ms": standstill}


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(values), 2), "max": round(max(values), 2),
            "min": round(min(values), 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.watchdog_bench",
                                description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--time-scale", type=float, default=10.0)
    p.add_argument("--timeout-ms", type=int, default=100)
    args = p.parse_args(argv)
    if args.trials < 1 or not args.time_scale > 0 or not 1 <= args.timeout_ms <= 0xFFFF:
        print("watchdog_bench: need --trials >= 1, --time-scale > 0, --timeout-ms 1..65535",
              file=sys.stderr)
        return 2
    machine = Machine(load_config(None).with_overrides(None, args.time_scale))
    try:
        machine.start()
        can_result = _can_trials(machine, args.trials, args.timeout_ms)
        modbus_result = _modbus_trials(machine, args.trials, args.timeout_ms)
    except BenchError as exc:
        print(f"watchdog_bench: {exc}", file=sys.stderr)
        return 1
    finally:
        machine.close()
    out = {"time_scale": args.time_scale, "watchdog_ms": args.timeout_ms,
           "trials": args.trials}
    for name, result in (("canopen_heartbeat", can_result), ("modbus_comm_timeout",
                                                              modbus_result)):
        out[name] = {"trip_after_watchdog_time_wall_ms": _summary(result["late_ms"]),
                     "stop_to_standstill_machine_ms": _summary(result["standstill_ms"])}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
