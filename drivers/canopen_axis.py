"""A CANopen CiA 402 drive axis (canopen ``BaseNode402`` over a shared :class:`CanNetwork`).

- Connect: NMT pre-operational, PDO mapping read from the drive (SDO), NMT operational; the
  statusword and actual position then arrive by TPDO on every SYNC (``_read_state`` sends
  nothing). A TPDO older than ``status_timeout`` s means the drive is silent:
  CommunicationTimeout.
- Enable through the CiA 402 state machine (``BaseNode402.state``).
- Homing: mode 6, controlword bit 4 rising edge, done when the statusword shows homing
  attained + target reached; then 0x0F is sent (``homing()`` in canopen leaves bit 4 set, so
  the next set-point would have no rising edge) and the mode goes back to profile position.
- Profile-position move: target by RPDO (SDO if the drive maps it into none), then the
  set-point handshake: controlword new-set-point (bit 4, with change-immediately), wait for
  set-point acknowledge (statusword bit 12), clear bit 4. A lost frame (no acknowledge in
  time) is retried a bounded number of times. Profile velocity / acceleration go by SDO, only
  when they change.
- EMCY (or the fault state) -> :class:`DriveAlarm` with the error code (0x8130: "heartbeat
  lost", the drive stopped hearing the controller's heartbeat).
- SDO requests are retried ``retries`` more times before CommunicationTimeout; the SDO client is
  held for one try at a time, not a whole retry loop.
- Stops from any thread: ``stop``/``quick_stop`` send their controlword at once (by RPDO: one
  frame), waiting neither for a move's set-point handshake nor for a wait in another thread. A
  move or homing start overtaken by a stop sends nothing more and raises MotionCancelled. A
  quick stop leaves the drive in QUICK STOP ACTIVE, energised and holding (reported enabled);
  the next move returns it to OPERATION ENABLED first.
- Watchdog: with ``watchdog_s`` > 0, :meth:`CanopenAxis.connect` writes the drive's consumer
  heartbeat time 0x1016:01 = (master node id << 16) | ms, watching the heartbeat the
  :class:`CanNetwork` produces; a polite :meth:`CanopenAxis.close` writes 0 (off) again.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import can
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.axis import Axis, DriveState
from drivers.can_network import CanNetwork
from drivers.errors import (
    CommunicationTimeout,
    DriveAlarm,
    DriverConfigError,
    MotionCancelled,
    ProtocolError,
)
from drivers.protocol import cia402

T = TypeVar("T")

# statusword / controlword (CiA 402)
SW_FAULT_MASK, SW_FAULT = 0x4F, 0x08
SW_STATE_MASK, SW_OPERATION_ENABLED, SW_QUICK_STOP_ACTIVE = 0x6F, 0x27, 0x07
SW_TARGET_REACHED = 1 << 10
SW_SET_POINT_ACK = 1 << 12
SW_HOMING_ERROR = 1 << 13
CW_ENABLE_OPERATION = 0x0F
CW_NEW_SET_POINT = 1 << 4
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_HALT = 1 << 8
CW_QUICK_STOP = 0x0B
CW_FAULT_RESET = 0x80
MODE_PROFILE_POSITION = 1
MODE_HOMING = 6
ALARM_HOMING_ERROR = 0x4A
HEARTBEAT_LOST_TEXT = "heartbeat lost: the drive's heartbeat consumer timed out (0x1016)"
SDO_ABORT_NO_OBJECT = 0x06020000

log = logging.getLogger(__name__)

_LIBRARY_ERRORS = (SdoCommunicationError, SdoAbortedError, RuntimeError, ValueError, KeyError,
                   can.CanError, OSError, AssertionError)


def default_eds() -> Path:
    """The EDS of the chipcell CiA 402 axis (beside drivers/protocol/cia402.py)."""
    return Path(__file__).with_name("protocol") / "cia402_axis.eds"


class CanopenAxis(Axis):
    """CiA 402 node ``node_id`` on ``network``; ``eds`` its object dictionary file.

    ``ack_timeout`` (s) is how long a set-point may wait for its acknowledge per try,
    ``status_timeout`` (s) how old the last TPDO may be, ``homing_method`` (0x6098) is
    written before homing when given. ``watchdog_s`` (s, 0 = off, at most 65.535) is the
    drive's heartbeat consumer time for the network's heartbeat (which must be shorter).
    """

    def __init__(
        self,
        name: str,
        network: CanNetwork,
        node_id: int,
        *,
        unit: str,
        scale: float,
        default_velocity: float,
        default_accel: float,
        eds: str | Path | None = None,
        homing_method: int | None = None,
        sdo_timeout: float = 0.3,
        retries: int = 2,
        ack_timeout: float = 0.3,
        status_timeout: float = 1.0,
        watchdog_s: float = 0.0,
        tolerance: float = 0.001,
        poll_interval: float = 0.002,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(name, unit, scale, default_velocity=default_velocity,
                         default_accel=default_accel, tolerance=tolerance,
                         poll_interval=poll_interval, clock=clock, sleep=sleep)
        if not 1 <= node_id <= 127:
            raise ValueError(f"axis {name}: CANopen node id must be 1..127, got {node_id}")
        if not 0.0 <= watchdog_s <= 65.535:
            raise DriverConfigError(f"drivers.axes.{name}.watchdog_s",
                                    f"must be 0 (off) .. 65.535 s, got {watchdog_s}")
        if watchdog_s > 0 and not 0 < network.heartbeat_s < watchdog_s:
            raise DriverConfigError(
                f"drivers.axes.{name}.watchdog_s",
                f"{watchdog_s} s needs a controller heartbeat shorter than that "
                f"(drivers.can.heartbeat_s is {network.heartbeat_s} s)")
        self.network = network
        self.watchdog_s = float(watchdog_s)
        self.node_id = node_id
        self.eds = Path(eds) if eds else default_eds()
        self.homing_method = homing_method
        self.retries = retries
        self.ack_timeout = ack_timeout
        self.status_timeout = status_timeout
        self.node = BaseNode402(node_id, str(self.eds))
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout
        self._lock = threading.RLock()
        self._sdo_lock = threading.RLock()  # canopen's SDO client runs one transfer at a time
        self._last_tpdo = -1.0
        self._tpdo_seen = threading.Condition()  # notified on every TPDO with the statusword
        self._emcy: EmcyError | None = None
        self._controlword = 0
        self._homing = False
        self._homed = False
        self._want_enabled = False
        self._profile: dict[int, int] = {}
        self._connected = False
        self._tx_lock = threading.Lock()  # one controlword frame at a time, stops included
        self._stops = 0  # stops sent so far: a move started before the latest one is void
        self._watchdog_written = False

    # --- connection -------------------------------------------------------------------------
    def connect(self) -> None:
        """Attach to the network, read the PDO mapping, go NMT operational."""
        net = self.network.network
        net.add_node(self.node)
        try:
            device_type = int(self._retry("read device type", lambda: self.node.sdo[0x1000].raw))
            if device_type & 0xFFFF != 402:
                raise ProtocolError(f"axis {self.name}: node {self.node_id} is not a CiA 402 "
                                    f"drive (device type 0x{device_type:08X})", self.name)
            self._write_consumer_heartbeat()
            self.node.nmt.state = "PRE-OPERATIONAL"
            with _quiet_mode_warnings():
                self._retry("read PDO mapping",
                            lambda: self.node.setup_402_state_machine(True))
            if 0x6041 not in self.node.tpdo_pointers or 0x6064 not in self.node.tpdo_pointers:
                raise ProtocolError(f"axis {self.name}: statusword/position are not in a TPDO",
                                    self.name)
            self._pointer(0x6041, tpdo=True).pdo_parent.add_callback(self._on_tpdo)
            self.node.emcy.add_callback(self._on_emcy)
            self.node.nmt.state = "OPERATIONAL"
            self._wait_tpdo(max(self.status_timeout, 0.5))
        except Exception:
            self._detach()
            raise
        self._connected = True

    def _on_tpdo(self, _map: Any) -> None:
        with self._tpdo_seen:
            self._last_tpdo = time.monotonic()
            self._tpdo_seen.notify_all()

    def _next_tpdo(self, timeout: float) -> bool:
        """Block until the next TPDO (True) or ``timeout`` s (False); no busy polling."""
        with self._tpdo_seen:
            start = self._last_tpdo
            return self._tpdo_seen.wait_for(lambda: self._last_tpdo != start,
                                            max(0.0, timeout))

    def _on_emcy(self, emcy: EmcyError) -> None:
        self._emcy = emcy if emcy.code else None

    def _wait_tpdo(self, timeout: float) -> None:
        if not self._next_tpdo(timeout):
            raise CommunicationTimeout(f"axis {self.name}: no TPDO from node {self.node_id} "
                                       f"within {timeout} s (is SYNC running?)", self.name)

    def _fresh(self) -> None:
        """Wait for two TPDOs: the cached statusword then reflects every frame sent before."""
        self._wait_tpdo(self.status_timeout)
        self._wait_tpdo(self.status_timeout)

    def _detach(self) -> None:
        net = self.network.network
        self.node.pdo.stop()
        if net.nodes.get(self.node_id) is self.node:
            del net[self.node_id]

    def _write_consumer_heartbeat(self) -> None:
        """0x1016:01 = watch the controller's heartbeat for ``watchdog_s`` (0 = off). With
        the watchdog off, a drive without 0x1016 is fine (it has nothing to switch off)."""
        value = 0
        if self.watchdog_s > 0:
            value = cia402.consumer_heartbeat(self.network.master_node_id,
                                              round(self.watchdog_s * 1000))
        data = struct.pack("<I", value)
        try:
            self._retry("write consumer heartbeat time 0x1016:01",
                        lambda: self.node.sdo.download(0x1016, 1, data))
        except ProtocolError as exc:
            cause = exc.__cause__
            if value or getattr(cause, "code", None) != SDO_ABORT_NO_OBJECT:
                raise
            return
        self._watchdog_written = value != 0

    def consumer_heartbeat_time(self) -> tuple[int, int]:
        """(producer node id, time in ms) the drive's 0x1016:01 holds, read by SDO."""
        raw = self._retry("read 0x1016:01", lambda: self.node.sdo.upload(0x1016, 1))
        return cia402.split_consumer_heartbeat(int.from_bytes(raw[:4], "little"))

    def _close(self) -> None:
        if self._connected:
            self._connected = False
            if self._watchdog_written:
                self._watchdog_written = False
                try:  # a polite close: the drive must not fault once the heartbeat stops
                    self._retry("switch the heartbeat consumer off",
                                lambda: self.node.sdo.download(0x1016, 1, bytes(4)))
                except (CommunicationTimeout, ProtocolError) as exc:
                    log.warning("axis %s: could not switch the heartbeat consumer off: %s",
                                self.name, exc)
            self._detach()

    # --- helpers ----------------------------------------------------------------------------
    def _retry(self, what: str, call: Callable[[], T]) -> T:
        """Run an SDO-based ``call`` with bounded retries, one transfer at a time per node.

        Before each try, replies that came too late for an earlier (timed-out) request are
        dropped, or they would be taken for the answer to this one.
        """
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(0.02)  # let a late reply arrive, then drop it
            with self._sdo_lock:  # held for one try: another thread's SDO may go between
                self._drain_sdo()
                try:
                    return call()
                except SdoAbortedError as exc:
                    raise ProtocolError(f"axis {self.name}: {what}: SDO abort {exc}",
                                        self.name) from exc
                except _LIBRARY_ERRORS as exc:
                    last = exc
        raise CommunicationTimeout(f"axis {self.name}: {what} failed after {self.retries + 1} "
                                   f"tries: {last}", self.name) from last

    def _drain_sdo(self) -> None:
        responses = self.node.sdo.responses
        while not responses.empty():
            with contextlib.suppress(queue.Empty):
                responses.get_nowait()

    def _pointer(self, index: int, tpdo: bool = False) -> Any:
        """The PDO variable mapping ``index`` (typed loosely by canopen)."""
        return (self.node.tpdo_pointers if tpdo else self.node.rpdo_pointers)[index]

    def _sdo_write(self, index: int, value: int) -> None:
        def write() -> None:
            self.node.sdo[index].raw = value

        self._retry(f"write 0x{index:04X}", write)

    def _send_controlword(self, value: int, stops: int | None = None) -> None:
        """By RPDO when the drive maps the controlword into one, else by SDO. ``stops``: the
        stop count when the move sending this began; if a stop came since, nothing is sent
        and MotionCancelled is raised."""
        with self._tx_lock:
            if stops is not None and stops != self._stops:
                raise MotionCancelled(self.name, f"axis {self.name}: move overtaken by a stop; "
                                                 f"controlword 0x{value:04X} not sent")
            if self._send_by_rpdo(value):
                return
        self._sdo_write(0x6040, value)

    def _send_stop(self, value: int) -> None:
        """A stop controlword at once, from any thread: no move lock, one frame. A homing in
        progress is abandoned (the axis is not homed then)."""
        with self._tx_lock:
            self._stops += 1
            if self._homing:
                self._homing = False
                self._homed = False
            if self._send_by_rpdo(value):
                return
        self._sdo_write(0x6040, value)

    def _check_not_overtaken(self, stops: int, what: str) -> None:
        with self._tx_lock:
            if stops != self._stops:
                raise MotionCancelled(self.name, f"axis {self.name}: {what} overtaken by a "
                                                 "stop; not started")

    def _send_by_rpdo(self, value: int) -> bool:
        """The controlword in its RPDO (False if the drive maps it into none). Under
        ``_tx_lock``."""
        self._controlword = value
        if 0x6040 not in self.node.rpdo_pointers:
            return False
        pdo = self._pointer(0x6040)
        pdo.raw = value
        self._transmit(pdo.pdo_parent)
        return True

    def _transmit(self, pdo_map: Any) -> None:
        try:
            pdo_map.transmit()
        except (can.CanError, OSError) as exc:
            raise CommunicationTimeout(f"axis {self.name}: cannot send RPDO: {exc}",
                                       self.name) from exc

    def _statusword(self) -> int:
        age = time.monotonic() - self._last_tpdo
        if age > self.status_timeout:
            raise CommunicationTimeout(f"axis {self.name}: node {self.node_id} silent (last TPDO"
                                       f" {age:.2f} s ago)", self.name)
        return int(self.node.tpdo_values.get(0x6041, 0))

    def _wait_status(self, done: Callable[[int], bool], timeout: float) -> int | None:
        """TPDO statusword once ``done`` holds (checked on each TPDO); None after timeout."""
        deadline = time.monotonic() + timeout
        while True:
            sw = self._statusword()
            if done(sw):
                return sw
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._next_tpdo(min(left, self.status_timeout))

    def _mode_display(self) -> int:
        return int(self.node.tpdo_values.get(0x6061, -1))

    def _set_mode(self, mode: int) -> None:
        if 0x6061 in self.node.tpdo_pointers and self._mode_display() == mode:
            return
        self._sdo_write(0x6060, mode)
        if 0x6061 not in self.node.tpdo_pointers:
            return
        deadline = time.monotonic() + max(0.5, 5 * self.ack_timeout)
        while self._mode_display() != mode:
            self._statusword()
            left = deadline - time.monotonic()
            if left <= 0:
                raise CommunicationTimeout(f"axis {self.name}: drive did not switch to mode "
                                           f"{mode}", self.name)
            self._next_tpdo(min(left, self.status_timeout))

    def _state_to(self, target: str) -> None:
        def change() -> None:
            self.node.state = target

        self._raise_if_faulted()
        self._retry(f"state {target}", change)

    def _raise_if_faulted(self) -> None:
        state = self._read_state()
        if state.alarm_code:
            raise DriveAlarm(self.name, state.alarm_code, state.alarm_text)

    # --- hooks ------------------------------------------------------------------------------
    def _enable(self) -> None:
        with self._lock:
            self._want_enabled = True
            self._fresh()
            self._set_mode(MODE_PROFILE_POSITION)
            self._state_to("OPERATION ENABLED")
            self._controlword = CW_ENABLE_OPERATION

    def _disable(self) -> None:
        with self._lock:
            self._want_enabled = False
            self._fresh()
            self._state_to("SWITCH ON DISABLED")

    def _start_homing(self) -> None:
        stops = self._stops  # before the lock: a stop while waiting for it voids the homing
        with self._lock:
            if self.homing_method is not None:
                self._sdo_write(0x6098, self.homing_method)
            self._homed = False
            self._set_mode(MODE_HOMING)
            self._check_not_overtaken(stops, "homing")
            self._state_to("OPERATION ENABLED")
            self._send_controlword(CW_ENABLE_OPERATION, stops)
            with self._tx_lock:
                if stops != self._stops:
                    raise MotionCancelled(self.name, f"axis {self.name}: homing overtaken by "
                                                     "a stop; not started")
                self._homing = True
            try:
                self._send_controlword(CW_ENABLE_OPERATION | CW_NEW_SET_POINT, stops)
            except MotionCancelled:
                self._homing = False
                raise
            self._fresh()  # the statusword now reflects the homing start, not the past

    def _finish_homing(self) -> None:
        with self._lock:
            self._send_controlword(CW_ENABLE_OPERATION)  # bit 4 low again (NOTES: canopen quirk)
            self._homing = False
            self._homed = True
            self._set_mode(MODE_PROFILE_POSITION)

    def _start_move(self, target: int, velocity: int, accel: int) -> None:
        stops = self._stops  # before the lock: a stop while waiting for it voids the move
        with self._lock:
            sw = self._statusword()
            self._raise_if_faulted()
            if sw & SW_STATE_MASK == SW_QUICK_STOP_ACTIVE and self._want_enabled:
                self._check_not_overtaken(stops, "move")  # a stop since move_to: stay stopped
                self._state_to("OPERATION ENABLED")  # transition 16: resume after a quick stop
                self._controlword = CW_ENABLE_OPERATION
                self._fresh()
                sw = self._statusword()
            if sw & SW_STATE_MASK != SW_OPERATION_ENABLED:
                raise ProtocolError(f"axis {self.name}: drive is not enabled (statusword "
                                    f"0x{sw:04X}); enable() first", self.name)
            if self._homing:
                raise ProtocolError(f"axis {self.name}: homing in progress", self.name)
            self._set_mode(MODE_PROFILE_POSITION)
            for index, value in ((0x6081, velocity), (0x6083, accel), (0x6084, accel)):
                if self._profile.get(index) != value:
                    self._sdo_write(index, value)
                    self._profile[index] = value
            if 0x607A in self.node.rpdo_pointers:
                self._pointer(0x607A).raw = target  # goes out with the controlword's RPDO
            else:
                self._sdo_write(0x607A, target)
            for _ in range(self.retries + 1):
                # bit 4 low first, so the set-point below is a rising edge; ack must be clear
                self._send_controlword(CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY, stops)
                self._wait_status(lambda s: not s & SW_SET_POINT_ACK, self.ack_timeout)
                self._send_controlword(CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY
                                       | CW_NEW_SET_POINT, stops)
                if self._wait_status(lambda s: bool(s & SW_SET_POINT_ACK),
                                     self.ack_timeout) is not None:
                    self._send_controlword(CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY, stops)
                    return
                self._raise_if_faulted()
            self._send_controlword(CW_ENABLE_OPERATION | CW_CHANGE_IMMEDIATELY, stops)
            raise CommunicationTimeout(
                f"axis {self.name}: set-point to {target} counts not acknowledged after "
                f"{self.retries + 1} tries (statusword 0x{self._statusword():04X}, mode "
                f"{self._mode_display()})", self.name)

    def sample_position(self) -> float:
        """0x6064 by SDO upload (the TPDO copy is only as fresh as the last SYNC)."""
        counts = self._retry("read 0x6064", lambda: int(self.node.sdo[0x6064].raw))
        return self.from_counts(counts)

    def _stop(self) -> None:
        self._send_stop(CW_ENABLE_OPERATION | CW_HALT)

    def _quick_stop(self) -> None:
        self._send_stop(CW_QUICK_STOP)

    def _reset_alarm(self) -> None:
        with self._lock:
            self._fresh()  # the fault state may not have reached the cache yet
            self._send_controlword(0)
            self._send_controlword(CW_FAULT_RESET)
            self._fresh()
            cleared = self._wait_status(lambda s: s & SW_FAULT_MASK != SW_FAULT,
                                        max(0.5, 5 * self.ack_timeout))
            self._send_controlword(0)
            if cleared is None:
                code = self._alarm_code()
                raise DriveAlarm(self.name, code, _emcy_text(code) + " (reset refused)")
            self._emcy = None
            self._homing = False
            self._profile.clear()  # rewrite profile velocity/accel with the next move
            if self._want_enabled:
                self._enable()

    def _alarm_code(self) -> int:
        if self._emcy is not None:
            return int(self._emcy.code)
        try:
            return int(self._retry("read error code", lambda: self.node.sdo[0x603F].raw))
        except (CommunicationTimeout, ProtocolError):
            return 0xFFFF

    def _read_state(self) -> DriveState:
        sw = self._statusword()
        faulted = sw & SW_FAULT_MASK == SW_FAULT
        code, text = 0, ""
        if faulted or self._emcy is not None:
            code = self._alarm_code() or 0xFFFF
            text = _emcy_text(code)
        elif self._homing and sw & SW_HOMING_ERROR:
            code, text = ALARM_HOMING_ERROR, "homing error"
        reached = bool(sw & SW_TARGET_REACHED)
        quick_stopped = sw & SW_STATE_MASK == SW_QUICK_STOP_ACTIVE  # energised; bit 10: at rest
        enabled = sw & SW_STATE_MASK == SW_OPERATION_ENABLED or quick_stopped
        if self._homing:
            homed = reached and bool(sw & SW_SET_POINT_ACK)
            moving = not homed
        else:
            homed = self._homed
            moving = enabled and not reached
        return DriveState(
            enabled=enabled, homed=homed, moving=moving,
            in_position=enabled and reached and not self._homing,
            alarm_code=code, alarm_text=text,
            position_counts=int(self.node.tpdo_values.get(0x6064, 0)),
        )

    def sdo_read(self, index: int, subindex: int = 0) -> int:
        """Read one object by SDO (for diagnostics and the benchmark)."""
        obj = self.node.sdo[index] if subindex == 0 else self.node.sdo[index][subindex]
        return int(self._retry(f"read 0x{index:04X}", lambda: obj.raw))


def _emcy_text(code: int) -> str:
    """What an EMCY / 0x603F error code means (0x8130 names the lost heartbeat)."""
    if code == cia402.EMCY_HEARTBEAT:
        return HEARTBEAT_LOST_TEXT
    return (cia402.EMCY_TEXT.get(code) or EmcyError(code, 0, b"", 0.0).get_desc()
            or f"error 0x{code:04X}")


class _ModeWarningFilter(logging.Filter):
    """Drops canopen's "Operation Mode not configured in node N's PDOs" warning: a drive that
    maps 0x6060 to no RPDO is fine here (the mode is set by SDO, rarely)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Operation Mode not configured" not in record.getMessage()


@contextlib.contextmanager
def _quiet_mode_warnings() -> Iterator[None]:
    p402_log = logging.getLogger("canopen.profiles.p402")
    flt = _ModeWarningFilter()
    p402_log.addFilter(flt)
    try:
        yield
    finally:
        p402_log.removeFilter(flt)
