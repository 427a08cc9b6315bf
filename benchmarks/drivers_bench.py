"""Driver round trips against a ``chipcell-sim`` subprocess: ``python -m benchmarks.drivers_bench``.

Measures, on loopback, the median (and 95th percentile) of

- a Modbus read-status round trip (input command .. present alarm, 6 registers) over TCP and
  RTU through :class:`ModbusLink`, beside the stock pymodbus client as the baseline (its RTU
  client polls in 1 ms steps: >= 2 ms a reply; ours wakes on the first byte);
- a CANopen SDO expedited upload round trip (statusword 0x6041) over the socketcand hub and
  SLCAN through :class:`CanopenAxis`, beside the bare canopen SDO client as the baseline;
- a sim camera grab (trigger, render, transfer, decode) of the top and bottom cameras.

Targets (issue 5): Modbus <= 1 ms, SDO <= 1 ms, camera grab <= 30 ms. ``--json`` prints one
JSON object instead of the table.

``--quick-stop N`` measures instead, N times per backend, how long a ``quick_stop()`` called
while another thread waits on the moving axis (``wait_in_position``, polling) takes to put the
stop command on the wire: Modbus TCP and RTU through a relay between driver and sim that stamps
the STOP write as it passes (:class:`WireTap`), CANopen (socketcand hub and SLCAN) by an
independent python-can client on the hub that stamps the quick-stop RPDO as it arrives.

The sim is started with ``chipcell-sim`` (or ``python -m sim.main``) as a child process and
stopped with SIGTERM at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import selectors
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from typing import Any

import can
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.framer import FramerType

from controller.demo.ready import MACHINE_AXES
from drivers.axis import Axis
from drivers.camera import SimCamera
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.errors import DriverError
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


# --- quick-stop latency ---------------------------------------------------------------------
# FC16 to input_command (0x007C, 2 registers, 4 bytes) with STOP (bit 5) set, level 0
STOP_PDU = bytes.fromhex("10 007C 0002 04 0000 0020")
CW_QUICK_STOP_LE = bytes([0x0B, 0x00])  # controlword 0x000B, the first 2 bytes of RPDO1


class WireTap:
    """A byte relay between the driver and the sim that stamps (``time.perf_counter``) every
    driver-to-sim chunk containing ``pattern``: TCP (:meth:`tcp`, every connection the driver
    opens, reconnects included) or a pty pair (:meth:`pty`). ``endpoint`` is where the driver
    connects instead of the sim."""

    def __init__(self, pattern: bytes) -> None:
        self.pattern = pattern
        self.seen: list[float] = []
        self.endpoint: Any = None
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._peer: dict[int, int] = {}  # fd -> the fd its bytes go to
        self._driver_side: set[int] = set()
        self._upstream: Callable[[], int] | None = None
        self._owned: list[Callable[[], None]] = []
        self._tail = b""
        self._thread = threading.Thread(target=self._run, name="wire-tap", daemon=True)

    @classmethod
    def tcp(cls, host: str, port: int, pattern: bytes) -> WireTap:
        tap = cls(pattern)
        server = socket.create_server(("127.0.0.1", 0))
        tap._owned.append(server.close)
        tap.endpoint = server.getsockname()
        tap._sel.register(server, selectors.EVENT_READ, "accept")
        sockets: dict[int, socket.socket] = {}

        def accept() -> None:
            client, _ = server.accept()
            upstream = socket.create_connection((host, port))
            for sock in (client, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sockets[sock.fileno()] = sock
                tap._owned.append(sock.close)
            tap._pair(client.fileno(), upstream.fileno())

        tap._accept = accept  # type: ignore[method-assign]
        tap._thread.start()
        return tap

    @classmethod
    def pty(cls, device: str, pattern: bytes) -> WireTap:
        tap = cls(pattern)
        master, slave = os.openpty()
        tty.setraw(slave)
        upstream = os.open(device, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(upstream)
        for fd in (master, slave, upstream):
            tap._owned.append(lambda fd=fd: os.close(fd))  # type: ignore[misc]
        tap.endpoint = os.ttyname(slave)
        tap._pair(master, upstream)
        tap._thread.start()
        return tap

    def _accept(self) -> None:
        raise RuntimeError("this tap accepts no connections")

    def _pair(self, driver: int, upstream: int) -> None:
        self._peer[driver], self._peer[upstream] = upstream, driver
        self._driver_side.add(driver)
        self._sel.register(driver, selectors.EVENT_READ, "data")
        self._sel.register(upstream, selectors.EVENT_READ, "data")

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.05):
                if key.data == "accept":
                    self._accept()
                    continue
                try:
                    data = os.read(key.fd, 65536)
                except OSError:
                    data = b""
                peer = self._peer.get(key.fd)
                if not data or peer is None:  # one side closed: forget the pair
                    for fd in (key.fd, peer):
                        if fd is not None and fd in self._peer:
                            self._sel.unregister(fd)
                            del self._peer[fd]
                    continue
                if key.fd in self._driver_side:
                    window = self._tail + data
                    if self.pattern in window:
                        self.seen.append(time.perf_counter())
                        window = b""
                    self._tail = window[-len(self.pattern):]
                with contextlib.suppress(OSError):
                    os.write(peer, data)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._sel.close()
        for close in reversed(self._owned):
            with contextlib.suppress(OSError):
                close()


class FrameTap:
    """An independent python-can client on the hub stamping each ``can_id`` frame whose data
    starts with ``prefix``."""

    def __init__(self, ready: dict[str, Any], can_id: int, prefix: bytes) -> None:
        sc = ready["can"]["socketcand"]
        self.bus = can.Bus(interface="socketcand", channel=sc["channel"], host=sc["host"],
                           port=sc["port"], tcp_tune=True)
        self.can_id, self.prefix = can_id, prefix
        self.seen: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-tap", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == self.can_id \
                    and bytes(msg.data).startswith(self.prefix):
                self.seen.append(time.perf_counter())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def stop_latency(axis: Axis, seen: list[float], rounds: int) -> dict[str, float]:
    """Median, p95 and max (ms) from ``quick_stop()`` called, while a second thread polls
    ``wait_in_position`` on the moving axis, to the stop command stamped in ``seen``."""
    m = MACHINE_AXES[axis.name]
    lo, hi = float(m["min"]), float(m["max"])
    ends = (lo + 0.2 * (hi - lo), lo + 0.8 * (hi - lo))
    axis.enable()
    axis.home(30.0)
    samples: list[float] = []
    for i in range(rounds):
        axis.move_to(ends[i % 2], velocity=(hi - lo) / 4.0)
        waiter = threading.Thread(target=_wait_quietly, args=(axis,), name="waiter")
        waiter.start()
        time.sleep(0.03)  # the waiter is polling now
        count = len(seen)
        t0 = time.perf_counter()
        axis.quick_stop()
        deadline = time.monotonic() + 1.0
        while len(seen) == count and time.monotonic() < deadline:
            time.sleep(0.0005)
        waiter.join(5.0)
        if len(seen) > count:
            samples.append((seen[count] - t0) * 1000.0)
        axis.wait_in_position(5.0)
    samples.sort()
    if not samples:
        raise RuntimeError(f"axis {axis.name}: no stop command seen on the wire")
    return {"median_ms": statistics.median(samples),
            "p95_ms": samples[min(len(samples) - 1, int(0.95 * len(samples)))],
            "max_ms": samples[-1], "n": float(len(samples)), "rounds": float(rounds)}


def _wait_quietly(axis: Axis) -> None:
    with contextlib.suppress(DriverError):
        axis.wait_in_position(30.0)


def bench_quick_stop(ready: dict[str, Any], rounds: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    mb = ready["modbus"]
    m = MACHINE_AXES["x"]
    for transport in ("tcp", "rtu"):
        if transport == "tcp":
            tap = WireTap.tcp(mb["tcp"]["host"], mb["tcp"]["port"], STOP_PDU)
            link = ModbusLink.tcp(*tap.endpoint)
        else:
            tap = WireTap.pty(mb["rtu"]["port"], STOP_PDU)
            link = ModbusLink.rtu(tap.endpoint, mb["rtu"]["baudrate"])
        axis = ModbusAxis("x", link, mb["devices"]["x"], unit=m["unit"], scale=m["scale"],
                          default_velocity=m["v"], default_accel=m["a"])
        try:
            out[f"modbus_{transport}"] = stop_latency(axis, tap.seen, rounds)
        finally:
            link.close()
            tap.close()
    cn = ready["can"]
    for interface, name in (("socketcand", "z"), ("slcan", "theta")):
        sc = cn["socketcand"]
        net = (CanNetwork("socketcand", sc["channel"], host=sc["host"], port=sc["port"])
               if interface == "socketcand" else CanNetwork("slcan", cn["slcan"]["port"]))
        node = cn["nodes"][name]
        frames = FrameTap(ready, 0x200 + node, CW_QUICK_STOP_LE)
        m = MACHINE_AXES[name]
        try:
            with net.open():
                drive = CanopenAxis(name, net, node, eds=cn["eds"], unit=m["unit"],
                                    scale=m["scale"], default_velocity=m["v"],
                                    default_accel=m["a"])
                drive.connect()
                try:
                    out[f"canopen_{interface}"] = stop_latency(drive, frames.seen, rounds)
                finally:
                    drive.close()
        finally:
            frames.close()
    return out


def report_quick_stop(results: dict[str, Any]) -> str:
    labels = {"modbus_tcp": "Modbus TCP (x), STOP write", "modbus_rtu": "Modbus RTU (x), STOP "
              "write", "canopen_socketcand": "CANopen socketcand (z), RPDO",
              "canopen_slcan": "CANopen SLCAN (theta), RPDO"}
    lines = [f"{'quick_stop() -> on the wire':34s} {'median':>9s} {'p95':>9s} {'max':>9s}  n"]
    for key, label in labels.items():
        m = results[key]
        lines.append(f"{label:34s} {m['median_ms']:8.3f}  {m['p95_ms']:8.3f}  "
                     f"{m['max_ms']:8.3f}  {int(m['n'])}/{int(m['rounds'])}")
    return "\n".join(lines)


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
    parser = argparse.ArgumentParser(prog="python -m benchmarks.drivers_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-n", type=int, default=2000, help="round trips per measurement")
    parser.add_argument("--time-scale", type=float, default=1.0, help="sim time scale")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--quick-stop", type=int, default=0, metavar="N",
                        help="measure quick_stop() -> stop command on the wire instead, N "
                             "stops per backend")
    args = parser.parse_args(argv)
    if args.quick_stop > 0:
        with sim_process(args.time_scale) as ready:
            stops = bench_quick_stop(ready, args.quick_stop)
        print(json.dumps(stops, indent=2) if args.json else report_quick_stop(stops))
        return 0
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
