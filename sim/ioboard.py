"""The simulated serial IO board: the line protocol of :mod:`drivers.protocol.ioboard` on a pty.

Outputs drive the world (vacuum and blow-off valves, light levels, substrate index); inputs
read it (nozzle vacuum, supply pressure, index done) and the fault board (e-stop, door).
Lines end in LF (CR and CR LF are taken too). Every line gets exactly one reply: a
malformed, garbled or over-long line gets an ``ERR`` reply, never silence, and nothing a
client sends can stop the board. ``SET INDEX 1`` and ``SET WAFER n`` are refused (``E06``)
while the door is open or the e-stop pressed; ``SET WAFER n`` also while an exchange runs or
the nozzle is below its safe height, and with ``E03`` for a slot the magazine lacks.
``TEMP_C`` reads the machine temperature sensor (:mod:`sim.physics.thermal`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from drivers.protocol import ioboard as proto
from sim.faults import FaultBoard
from sim.pty_bridge import PtyEndpoint
from sim.world import World, WorldError, WorldInterlockError

log = logging.getLogger(__name__)

_READ_TIMEOUT = 0.05  # s, real time: how often the thread looks at its stop flag


class IoBoardServer:
    """Serves one :class:`PtyEndpoint` (which the caller owns and closes)."""

    def __init__(self, world: World, faults: FaultBoard, endpoint: PtyEndpoint) -> None:
        self._world = world
        self._faults = faults
        self._endpoint = endpoint
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._buffer = b""
        self._discarding = False
        self._after_cr = False
        self.lines_served = 0

    @property
    def path(self) -> str:
        """The serial port path a client opens."""
        return self._endpoint.path

    def start(self) -> None:
        """Start answering in a background thread."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="sim-ioboard", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (within ~0.1 s). Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    # --- line handling ------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            data = self._endpoint.read(_READ_TIMEOUT)
            if data:
                for reply in self.feed(data):
                    self._endpoint.write(reply)

    def feed(self, data: bytes) -> list[bytes]:
        """Take bytes from the wire; return the reply line for every complete line in them."""
        self._buffer += data
        replies: list[bytes] = []
        while True:
            ends = [i for i in (self._buffer.find(b"\n"), self._buffer.find(b"\r")) if i >= 0]
            if not ends:
                if len(self._buffer) > proto.MAX_LINE:
                    if not self._discarding:
                        replies.append(_error(None, proto.ERR_TOO_LONG,
                                              f"line exceeds {proto.MAX_LINE} bytes"))
                    self._discarding = True
                    self._buffer = b""
                return replies
            end = min(ends)
            terminator = self._buffer[end : end + 1]
            line, self._buffer = self._buffer[:end] + b"\n", self._buffer[end + 1 :]
            after_cr, self._after_cr = self._after_cr, terminator == b"\r"
            if after_cr and terminator == b"\n" and line == b"\n":
                continue  # the LF of a CR LF pair
            if self._discarding:  # the tail of a line already answered as too long
                self._discarding = False
                continue
            reply = self.answer(line)
            if reply:  # b"": a reply lost on purpose (fault io_reply_lost)
                replies.append(reply)

    def answer(self, line: bytes) -> bytes:
        """The reply to one request line (with its newline); b"" when the fault board says
        this reply is lost (``io_reply_lost``: the request was carried out)."""
        self.lines_served += 1
        try:
            request = proto.decode_request(line)
        except proto.FrameError as exc:
            return _error(exc.seq, exc.code, str(exc))
        try:
            reply = self._execute(request)
            text = " ".join((request.command, *request.args))
            return b"" if self._faults.take_io_reply_lost(text) else reply
        except proto.FrameError as exc:
            return _error(request.seq, exc.code, str(exc))
        except ValueError as exc:
            return _error(request.seq, proto.ERR_ARGUMENT, str(exc))
        except Exception as exc:  # the board must answer whatever goes wrong inside
            log.exception("IO board failed on %r", line)
            return _error(request.seq, proto.ERR_MALFORMED, f"internal error: {exc}")

    def _execute(self, request: proto.Request) -> bytes:
        if request.command == "PING":
            return proto.Reply(request.seq, True,
                               {"banner": f"CHIPCELL-IO {proto.PROTOCOL_VERSION}"}).encode()
        if request.command == "STATUS":
            values = {name: self._read(name) for name in (*proto.OUTPUTS, *proto.INPUTS)}
            return proto.Reply(request.seq, True, values).encode()
        if request.command == "GET":
            name = request.args[0]
            return proto.Reply(request.seq, True, {name: self._read(name)}).encode()
        name, value = request.args[0], int(request.args[1])
        self._set(name, value)
        return proto.Reply(request.seq, True, {name: self._read(name)}).encode()

    # --- points -------------------------------------------------------------------------------
    def _set(self, name: str, value: int) -> None:
        world = self._world
        setters: dict[str, Callable[[int], None]] = {
            "VAC": lambda v: world.set_vacuum(bool(v)),
            "BLOW": lambda v: world.set_blow(bool(v)),
            "LIGHT_TOP": lambda v: world.set_light("top", v),
            "LIGHT_BOT": lambda v: world.set_light("bottom", v),
            "INDEX": self._set_index,
            "WAFER": self._set_wafer,
        }
        setters[name](value)

    def _set_index(self, value: int) -> None:
        if not value:
            return  # the board drops INDEX itself when the index is done
        if self._faults.door_open:
            raise proto.FrameError(proto.ERR_INTERLOCK, "INDEX refused: door open")
        if self._faults.estop:
            raise proto.FrameError(proto.ERR_INTERLOCK, "INDEX refused: e-stop pressed")
        self._world.start_index()

    def _set_wafer(self, value: int) -> None:
        if self._faults.door_open:
            raise proto.FrameError(proto.ERR_INTERLOCK, "WAFER refused: door open")
        if self._faults.estop:
            raise proto.FrameError(proto.ERR_INTERLOCK, "WAFER refused: e-stop pressed")
        try:
            self._world.start_wafer_exchange(value)
        except WorldInterlockError as exc:
            raise proto.FrameError(proto.ERR_INTERLOCK, str(exc)) from exc
        except WorldError as exc:
            raise proto.FrameError(proto.ERR_ARGUMENT, str(exc)) from exc

    def _read(self, name: str) -> str:
        world, faults = self._world, self._faults
        readers: dict[str, Callable[[], str]] = {
            "VAC": lambda: _bit(world.vacuum),
            "BLOW": lambda: _bit(world.blow),
            "LIGHT_TOP": lambda: str(world.light("top")),
            "LIGHT_BOT": lambda: str(world.light("bottom")),
            "INDEX": lambda: _bit(world.indexing),
            "VAC_KPA": lambda: f"{world.vacuum_kpa():.1f}",
            "SUPPLY_KPA": lambda: f"{world.supply_kpa():.1f}",
            "ESTOP": lambda: _bit(faults.estop),
            "DOOR": lambda: _bit(faults.door_open),
            "INDEX_DONE": lambda: _bit(world.index_done),
            "WAFER": lambda: str(world.wafer_slot),
            "WAFER_DONE": lambda: _bit(world.wafer_done),
            "TEMP_C": lambda: f"{world.temperature_c():.2f}",
        }
        return readers[name]()


def _bit(flag: bool) -> str:
    return "1" if flag else "0"


def _error(seq: int | None, code: str, text: str) -> bytes:
    clean = "".join(ch if " " <= ch <= "~" else "?" for ch in text)[:120]
    return proto.Reply(seq, False, {}, code, clean).encode()
