"""Modbus servers of the simulated X/Y drives: TCP on 127.0.0.1 and RTU on a pseudo-terminal.

Both transports serve the same :class:`sim.modbus_drive.AzDrive` objects by device id (one RS-485
line with several drives, or one TCP gateway in front of them), so a move started over TCP is
seen over RTU. pymodbus 3.16 ``SimDevice(action=...)`` carries every request to the drive
logic; the SimData layout mirrors the register map, so gaps and read-only registers get
exception 0x02 from pymodbus itself.

A request to an unknown device id, or to a drive silenced by the fault board, gets no reply
at all (the client times out), as on a real RS-485 line.

RTU needs a serial port pymodbus can open: the server opens one pty, the client another
(``rtu_path``), and a bridge thread copies bytes between them, optionally paced like a real
line at ``rtu_baudrate`` (``wire_delay``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import selectors
import threading
from collections.abc import Mapping

from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.protocol.az_map import RegisterMap
from sim.modbus_drive import AzDrive, DriveSilentError
from sim.pty_bridge import PtyEndpoint

_log = logging.getLogger(__name__)
_READBACK_FUNCTIONS = frozenset({6, 23})  # pymodbus reads back after these writes


def _exc(code: int) -> ExcCodes:
    try:
        return ExcCodes(code)
    except ValueError:
        return ExcCodes.DEVICE_FAILURE


def _simdata(register_map: RegisterMap) -> list[SimData]:
    regs = sorted(register_map.roles().values(), key=lambda r: r.address)
    return [
        SimData(r.address, count=r.words, values=0, datatype=DataType.REGISTERS,
                readonly=not r.writable)
        for r in regs
    ]


def _device(device_id: int, drive: AzDrive) -> SimDevice:
    async def action(
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if set_values is None and function_code in _READBACK_FUNCTIONS:
            words = drive.live_words()  # pymodbus reads back what a write left
            for addr, word in words.items():
                index = addr - start_address
                if 0 <= index < len(registers):
                    registers[index] = word
            return None
        values = None if set_values is None else [int(v) for v in set_values]
        try:
            result = drive.handle(function_code, address, count, values)
        except DriveSilentError:
            raise NoSuchIdException(f"drive {drive.axis_name} silent") from None
        if isinstance(result, int):
            return _exc(result)
        if result is not None:  # a read: the words asked for
            offset = address - start_address
            registers[offset:offset + len(result)] = result
        return None

    return SimDevice(id=device_id, simdata=_simdata(drive.map), action=action)


def _absent_device(register_map: RegisterMap) -> SimDevice:
    async def action(*_args: object) -> ExcCodes | None:
        raise NoSuchIdException("no such drive")

    return SimDevice(id=0, simdata=_simdata(register_map), action=action)


class ModbusDriveServer:
    """TCP and RTU servers for drives by device id. ``start()``, then ``tcp_port``/``rtu_path``."""

    def __init__(
        self,
        drives: Mapping[int, AzDrive],
        host: str = "127.0.0.1",
        tcp_port: int = 0,
        rtu_link_path: str | None = None,
        rtu_baudrate: int = 115200,
        wire_delay: bool = False,
    ) -> None:
        if not drives:
            raise ValueError("at least one drive is needed")
        for device_id in drives:
            if not 1 <= device_id <= 247:
                raise ValueError(f"Modbus device id must be 1..247, got {device_id}")
        self.drives = dict(drives)
        self.host = host
        self._tcp_port_asked = tcp_port
        self.rtu_baudrate = rtu_baudrate
        self._client_pty = PtyEndpoint(rtu_link_path, rtu_baudrate if wire_delay else None)
        self._server_pty = PtyEndpoint()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._bridge: threading.Thread | None = None
        self._stop = threading.Event()
        self._servers: list[ModbusTcpServer | ModbusSerialServer] = []
        self.tcp_port = 0
        self._started = threading.Event()
        self._error: BaseException | None = None

    @property
    def rtu_path(self) -> str:
        """The pty a Modbus RTU client opens."""
        return self._client_pty.path

    def _devices(self) -> list[SimDevice]:
        first = next(iter(self.drives.values()))
        devs = [_device(i, d) for i, d in sorted(self.drives.items())]
        return [*devs, _absent_device(first.map)]

    def start(self, timeout: float = 5.0) -> None:
        """Start both servers; raises TimeoutError/OSError if they do not come up."""
        self._thread = threading.Thread(target=self._run, name="modbus-server", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            self.close()
            raise TimeoutError("Modbus servers did not start in time")
        if self._error is not None:
            error = self._error
            self.close()
            raise OSError(f"Modbus servers failed to start: {error}") from error
        self._bridge = threading.Thread(target=self._copy, name="modbus-rtu-bridge", daemon=True)
        self._bridge.start()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except (OSError, RuntimeError) as exc:
            self._error = exc
            self._started.set()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._shutdown())
            loop.close()

    async def _serve(self) -> None:
        tcp = ModbusTcpServer(
            self._devices(), address=(self.host, self._tcp_port_asked),
            ignore_missing_devices=True,
        )
        await tcp.serve_forever(background=True)
        self._servers.append(tcp)
        server = tcp.transport
        sockets = getattr(server, "sockets", None) or []
        self.tcp_port = int(sockets[0].getsockname()[1]) if sockets else self._tcp_port_asked
        rtu = ModbusSerialServer(
            self._devices(), framer=FramerType.RTU, port=self._server_pty.path,
            baudrate=self.rtu_baudrate, ignore_missing_devices=True,
        )
        await rtu.serve_forever(background=True)
        self._servers.append(rtu)

    async def _shutdown(self) -> None:
        for server in self._servers:
            with contextlib.suppress(Exception):  # shutting down: report nothing more
                await server.shutdown()
        self._servers.clear()

    def _copy(self) -> None:
        a, b = self._client_pty, self._server_pty
        with selectors.DefaultSelector() as sel:
            sel.register(a.master_fd, selectors.EVENT_READ, (a, b))
            sel.register(b.master_fd, selectors.EVENT_READ, (b, a))
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.1):
                    src, dst = key.data
                    data = src.read(0)
                    if data:
                        dst.write(data)

    def close(self) -> None:
        """Stop the servers and the bridge, close the ptys. Safe to call twice."""
        self._stop.set()
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._bridge is not None:
            self._bridge.join(timeout=2.0)
        self._client_pty.close()
        self._server_pty.close()
