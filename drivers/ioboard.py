"""The serial IO board: vacuum, blow-off, pressures, lights, e-stop, door, substrate index.

One request, one checksummed reply line (codec: :mod:`drivers.protocol.ioboard`). A reply that
is missing, garbled (bad checksum, malformed) or answers another sequence number is retried up
to ``retries`` more times with a fresh sequence number; then a missing reply raises
:class:`CommunicationTimeout` and a garbled one :class:`IoBoardError`. An ``ERR`` reply from the
board is raised at once as :class:`IoBoardError` with its code, except E01/E05 (our request
reached the board garbled), which are retried like a garbled reply. Thread-safe: the port is
held for one try at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from drivers.errors import CommunicationTimeout, IoBoardError, ProtocolError
from drivers.modbus_link import RequestGate
from drivers.protocol.ioboard import (
    ERR_CHECKSUM,
    ERR_MALFORMED,
    FrameError,
    Reply,
    Request,
    decode_reply,
)

LIGHTS = {"top": "LIGHT_TOP", "bottom": "LIGHT_BOT"}
_RETRYABLE_ERR = (ERR_CHECKSUM, ERR_MALFORMED)


class SerialPort(Protocol):
    """What the board needs of a serial port (pyserial ``Serial`` or a test double)."""

    def write(self, data: bytes) -> Any: ...

    def readline(self) -> bytes: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class IoStatus:
    """Every output and input of the board (pressures in kPa below ambient)."""

    vacuum: bool
    blow: bool
    light_top: int
    light_bottom: int
    index: bool
    vacuum_kpa: float
    supply_kpa: float
    estop: bool
    door_open: bool
    index_done: bool


class IoBoard:
    """The IO board on ``port`` (a serial port object; see :meth:`open` for a device path)."""

    def __init__(self, port: SerialPort, *, name: str = "io", retries: int = 2,
                 timeout: float = 0.2, clock: Callable[[], float] = time.monotonic) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.name = name
        self.retries = retries
        self.timeout = timeout
        self._port = port
        self._clock = clock
        self._seq = 0
        self._gate = RequestGate(f"{name} serial port", busy_timeout=max(5.0, 4 * timeout))
        self._closed = False

    @classmethod
    def open(cls, device: str, baudrate: int = 115200, timeout: float = 0.2, retries: int = 2,
             name: str = "io") -> IoBoard:
        """Open the board on a serial device path (or a pyserial URL such as ``loop://``)."""
        import serial  # pyserial

        try:
            port = serial.serial_for_url(device, baudrate=baudrate, timeout=timeout,
                                         write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise CommunicationTimeout(f"{name}: cannot open serial port {device}: {exc}",
                                       name) from exc
        return cls(port, name=name, retries=retries, timeout=timeout)

    # --- outputs ----------------------------------------------------------------------------
    def set_vacuum(self, on: bool) -> None:
        """Vacuum valve on/off."""
        self._set("VAC", int(bool(on)))

    def set_blow(self, on: bool) -> None:
        """Blow-off valve on/off."""
        self._set("BLOW", int(bool(on)))

    def set_light(self, which: str, level: int) -> None:
        """Light ``which`` ("top" | "bottom") to ``level`` 0..255."""
        if which not in LIGHTS:
            raise ValueError(f"light must be one of {sorted(LIGHTS)}, got {which!r}")
        if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 255:
            raise ValueError(f"light level must be an integer 0..255, got {level!r}")
        self._set(LIGHTS[which], level)

    def start_index(self) -> None:
        """Start a substrate index (IoBoardError E06 if an interlock refuses it)."""
        self._set("INDEX", 1)

    # --- inputs -----------------------------------------------------------------------------
    def vacuum_kpa(self) -> float:
        """Nozzle vacuum, kPa below ambient."""
        return self._get_float("VAC_KPA")

    def supply_kpa(self) -> float:
        """Vacuum supply, kPa below ambient."""
        return self._get_float("SUPPLY_KPA")

    def estop(self) -> bool:
        """True while the e-stop is pressed."""
        return self._get_flag("ESTOP")

    def door_open(self) -> bool:
        """True while the door is open."""
        return self._get_flag("DOOR")

    def index_done(self) -> bool:
        """True once the last substrate index finished."""
        return self._get_flag("INDEX_DONE")

    def status(self) -> IoStatus:
        """All inputs and outputs in one request."""
        v = self.request("STATUS").values
        try:
            return IoStatus(
                vacuum=v["VAC"] == "1", blow=v["BLOW"] == "1", light_top=int(v["LIGHT_TOP"]),
                light_bottom=int(v["LIGHT_BOT"]), index=v["INDEX"] == "1",
                vacuum_kpa=float(v["VAC_KPA"]), supply_kpa=float(v["SUPPLY_KPA"]),
                estop=v["ESTOP"] == "1", door_open=v["DOOR"] == "1",
                index_done=v["INDEX_DONE"] == "1")
        except (KeyError, ValueError) as exc:
            raise ProtocolError(f"{self.name}: STATUS reply {v} lacks or garbles {exc}",
                                self.name) from exc

    def ping(self) -> str:
        """Check the board answers; returns its banner (e.g. "CHIPCELL-IO 1")."""
        banner = self.request("PING").values.get("banner", "")
        if not banner.startswith("CHIPCELL-IO"):
            raise ProtocolError(f"{self.name}: unexpected PING banner {banner!r}", self.name)
        return banner

    def close(self) -> None:
        """Close the serial port. Safe to call twice."""
        with self._gate.turn(self.name):
            if not self._closed:
                self._closed = True
                self._port.close()

    # --- transactions -----------------------------------------------------------------------
    def request(self, command: str, *args: str) -> Reply:
        """One request with retries; returns the OK reply (see module doc for the errors).

        Thread-safe; the port is held for one try at a time and requests are served in
        arrival order, so another thread's request waits at most for the one in flight, not
        for this one's retries."""
        garbled: FrameError | IoBoardError | None = None
        for _ in range(self.retries + 1):
            with self._gate.turn(self.name):
                if self._closed:
                    raise CommunicationTimeout(f"{self.name} is closed", self.name)
                self._seq = (self._seq + 1) % 256
                seq = self._seq
                self._port.reset_input_buffer()
                self._port.write(Request(seq, command, tuple(args)).encode())
                try:
                    reply = self._read_reply(seq)
                except FrameError as exc:
                    garbled = exc
                    continue
            if reply is None:
                continue
            if not reply.ok:
                err = IoBoardError(f"{self.name}: {command} {' '.join(args)} -> ERR "
                                   f"{reply.code} {reply.text}".replace("  ", " "),
                                   reply.code, self.name)
                if reply.code in _RETRYABLE_ERR:
                    garbled = err
                    continue
                raise err
            return reply
        what = f"{command} {' '.join(args)}".strip()
        if garbled is not None:
            if isinstance(garbled, IoBoardError):
                raise garbled
            raise IoBoardError(f"{self.name}: garbled reply to {what} after "
                               f"{self.retries + 1} tries: {garbled}", garbled.code,
                               self.name) from garbled
        raise CommunicationTimeout(f"{self.name}: no reply to {what} within {self.timeout} s"
                                   f" after {self.retries + 1} tries", self.name)

    def _read_reply(self, seq: int) -> Reply | None:
        """The reply to ``seq``; None if none came in time. Stale replies are skipped."""
        deadline = self._clock() + self.timeout
        while self._clock() <= deadline:
            line = self._port.readline()
            if not line:
                return None
            if not line.endswith(b"\n"):
                return None  # partial line: the rest did not come in time
            reply = decode_reply(line)
            if reply.seq == seq or (reply.seq is None and not reply.ok):
                return reply
        return None

    def _set(self, output: str, value: int) -> None:
        got = self.request("SET", output, str(value)).values.get(output)
        if got != str(value):
            raise ProtocolError(f"{self.name}: SET {output} {value} answered {output}={got}",
                                self.name)

    def _get(self, name: str) -> str:
        value = self.request("GET", name).values.get(name)
        if value is None:
            raise ProtocolError(f"{self.name}: GET {name} reply lacks {name}", self.name)
        return value

    def _get_float(self, name: str) -> float:
        text = self._get(name)
        try:
            return float(text)
        except ValueError as exc:
            raise ProtocolError(f"{self.name}: {name}={text!r} is not a number",
                                self.name) from exc

    def _get_flag(self, name: str) -> bool:
        text = self._get(name)
        if text not in ("0", "1"):
            raise ProtocolError(f"{self.name}: {name}={text!r} is not 0/1", self.name)
        return text == "1"

    # --- machine temperature and wafer magazine ---------------------------------------------
    def temperature_c(self) -> float:
        """Machine temperature reading, degrees Celsius."""
        return self._get_float("TEMP_C")

    def load_wafer(self, slot: int) -> None:
        """Start loading the wafer of magazine ``slot`` (1..99) onto the chuck (the one there
        is unloaded first); :meth:`wafer_done` says when it has finished. IoBoardError E03 for
        a slot the magazine lacks, E06 if an interlock refuses (door, e-stop, nozzle down,
        exchange already running)."""
        if isinstance(slot, bool) or not isinstance(slot, int) or not 1 <= slot <= 99:
            raise ValueError(f"wafer slot must be an integer 1..99, got {slot!r}")
        self._set("WAFER", slot)

    def unload_wafer(self) -> None:
        """Start unloading the wafer on the chuck back into the magazine."""
        self._set("WAFER", 0)

    def wafer_slot(self) -> int:
        """The magazine slot last asked for (0 = none / unloaded)."""
        text = self._get("WAFER")
        if not text.isdigit():
            raise ProtocolError(f"{self.name}: WAFER={text!r} is not a slot number", self.name)
        return int(text)

    def wafer_done(self) -> bool:
        """True once the last wafer load or unload finished (and before any)."""
        return self._get_flag("WAFER_DONE")
