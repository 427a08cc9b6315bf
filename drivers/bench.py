"""Driver round-trip benchmark against a ``chipcell-sim`` subprocess: ``python -m drivers.bench``.

Measures, on loopback, the median (and 95th percentile) of

- a Modbus read-status round trip (input command .. present alarm, 6 registers) over TCP and
  RTU through :class:`ModbusLink`, beside the stock pymodbus client as the baseline (its RTU
  client polls in 1 ms steps: >= 2 ms a reply; ours wakes on the first byte);
- a CANopen SDO expedited upload round trip (statusword 0x6041) over the socketcand hub and
  SLCAN through :class:`CanopenAxis`, beside the bare canopen SDO client as the baseline;
- a sim camera grab (trigger, render, transfer, decode) of the top and bottom cameras.

Targets (issue 5): Modbus <= 1 ms, SDO <= 1 ms, camera grab <= 30 ms. ``--json`` prints one
JSON object instead of the table. The sim is started with ``chipcell-sim`` (or
``python -m sim.main``) as a child process and stopped with SIGTERM at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import shutil
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.framer import FramerType

from drivers.camera import SimCamera
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.config import MACHINE_AXES
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import ModbusLink

TARGETS_MS = {"modbus": 1.0, "sdo": 1.0, "camera": 30.0}


@contextlib.contextmanager
def sim_process(time_scale: float, timeout: float = 30.0) -> Iterator[dict[str, Any]]:
    """Start the sim, yield its ready line, stop it (SIGTERM, then SIGKILL after 10 s)."""
    exe = shutil.which("chipcell-sim")
    cmd = [exe] if exe else [sys.executable, "-m", "sim.main"]
    proc = subprocess.Popen([*cmd, "--time-scale", str(time_scale)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        if proc.stdout is None:
            raise RuntimeError("no stdout pipe")
        fd = proc.stdout.fileno()
        data = b""
        deadline = time.monotonic() + timeout
        while b"\n" not in data:
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                raise RuntimeError("chipcell-sim did not print its ready line")
            if select.select([fd], [], [], min(left, 0.2))[0]:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise RuntimeError("chipcell-sim exited before its ready line")
                data += chunk
        yield json.loads(data.split(b"\n", 1)[0])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        if proc.stdout is not None:
            proc.stdout.close()


def measure(call: Callable[[], object], n: int, warmup: int = 20) -> dict[str, float]:
    """Median, p95 and max of ``n`` calls, in ms."""
    for _ in range(warmup):
        call()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        call()
        samples.append((time.perf_counter() - t0) * 1000.0)
    samples.sort()
    return {"median_ms": statistics.median(samples),
            "p95_ms": samples[min(len(samples) - 1, int(0.95 * len(samples)))],
            "max_ms": samples[-1], "n": float(n)}


def bench_modbus(ready: dict[str, Any], transport: str, n: int) -> dict[str, Any]:
    mb = ready["modbus"]
    if transport == "tcp":
        link = ModbusLink.tcp(mb["tcp"]["host"], mb["tcp"]["port"])
    else:
        link = ModbusLink.rtu(mb["rtu"]["port"], mb["rtu"]["baudrate"])
    m = MACHINE_AXES["x"]
    axis = ModbusAxis("x", link, mb["devices"]["x"], unit=m["unit"], scale=m["scale"],
                      default_velocity=m["v"], default_accel=m["a"])
    block = axis.map.input_command.address
    try:
        link.connect()
        driver = measure(lambda: link.read_registers(1, block, 6, "status", "x"), n)
        full = measure(lambda: axis.status, max(n // 4, 50))
    finally:
        link.close()
    # baseline: the stock pymodbus client on the same endpoint (the port is free again)
    client: Any
    if transport == "tcp":
        client = ModbusTcpClient(mb["tcp"]["host"], port=mb["tcp"]["port"], timeout=0.25)
    else:
        client = ModbusSerialClient(mb["rtu"]["port"], framer=FramerType.RTU,
                                    baudrate=mb["rtu"]["baudrate"], timeout=0.25)
    try:
        client.connect()
        baseline = measure(lambda: client.read_holding_registers(block, count=6, device_id=1),
                           max(n // 4, 50))
    finally:
        client.close()
    return {"read_status": driver, "axis_status_2_reads": full, "baseline_pymodbus": baseline}


def bench_sdo(ready: dict[str, Any], interface: str, n: int) -> dict[str, Any]:
    cn = ready["can"]
    if interface == "socketcand":
        sc = cn["socketcand"]
        net = CanNetwork("socketcand", sc["channel"], host=sc["host"], port=sc["port"])
    else:
        net = CanNetwork("slcan", cn["slcan"]["port"])
    m = MACHINE_AXES["z"]
    with net.open():
        axis = CanopenAxis("z", net, cn["nodes"]["z"], eds=cn["eds"], unit=m["unit"],
                           scale=m["scale"], default_velocity=m["v"], default_accel=m["a"])
        axis.connect()
        try:
            driver = measure(lambda: axis.sdo_read(0x6041), n)
            sdo = axis.node.sdo
            baseline = measure(lambda: sdo.upload(0x6041, 0), n)
        finally:
            axis.close()
    return {"sdo_upload": driver, "baseline_canopen_sdo": baseline}


def bench_camera(ready: dict[str, Any], n: int) -> dict[str, Any]:
    ep = ready["camera"]
    out: dict[str, Any] = {}
    for name in ("top", "bottom"):
        with SimCamera(ep["host"], ep["port"], name) as cam:
            out[name] = measure(lambda cam=cam: cam.grab(timeout=2.0), n, warmup=3)  # type: ignore[misc]
    return out


def run(n: int, time_scale: float) -> dict[str, Any]:
    with sim_process(time_scale) as ready:
        return {
            "modbus_tcp": bench_modbus(ready, "tcp", n),
            "modbus_rtu": bench_modbus(ready, "rtu", n),
            "canopen_socketcand": bench_sdo(ready, "socketcand", n),
            "canopen_slcan": bench_sdo(ready, "slcan", n),
            "camera": bench_camera(ready, max(n // 20, 20)),
        }


def report(results: dict[str, Any]) -> str:
    rows = [
        ("Modbus TCP read-status", results["modbus_tcp"]["read_status"], "modbus"),
        ("  stock pymodbus client (baseline)", results["modbus_tcp"]["baseline_pymodbus"], None),
        ("  axis.status (2 reads)", results["modbus_tcp"]["axis_status_2_reads"], None),
        ("Modbus RTU read-status", results["modbus_rtu"]["read_status"], "modbus"),
        ("  stock pymodbus client (baseline)", results["modbus_rtu"]["baseline_pymodbus"], None),
        ("CANopen SDO, socketcand", results["canopen_socketcand"]["sdo_upload"], "sdo"),
        ("  bare canopen SDO (baseline)", results["canopen_socketcand"]["baseline_canopen_sdo"],
         None),
        ("CANopen SDO, SLCAN", results["canopen_slcan"]["sdo_upload"], "sdo"),
        ("  bare canopen SDO (baseline)", results["canopen_slcan"]["baseline_canopen_sdo"], None),
        ("Sim camera grab, top 800x800", results["camera"]["top"], "camera"),
        ("Sim camera grab, bottom 640x640", results["camera"]["bottom"], "camera"),
    ]
    lines = [f"{'measurement':34s} {'median':>9s} {'p95':>9s} {'max':>9s}  target"]
    for label, m, target in rows:
        verdict = ""
        if target is not None:
            limit = TARGETS_MS[target]
            verdict = f"<= {limit:g} ms {'PASS' if m['median_ms'] <= limit else 'FAIL'}"
        lines.append(f"{label:34s} {m['median_ms']:8.3f}  {m['p95_ms']:8.3f}  "
                     f"{m['max_ms']:8.3f}  {verdict}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-n", type=int, default=2000, help="round trips per measurement")
    parser.add_argument("--time-scale", type=float, default=1.0, help="sim time scale")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    results = run(args.n, args.time_scale)
    print(json.dumps(results, indent=2) if args.json else report(results))
    ok = (all(results[k]["read_status"]["median_ms"] <= TARGETS_MS["modbus"]
              for k in ("modbus_tcp", "modbus_rtu"))
          and all(results[k]["sdo_upload"]["median_ms"] <= TARGETS_MS["sdo"]
                  for k in ("canopen_socketcand", "canopen_slcan"))
          and all(m["median_ms"] <= TARGETS_MS["camera"] for m in results["camera"].values()))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
