"""A simulated CANopen CiA 402 drive (canopen ``LocalNode``) on one axis: Z or theta.

Object dictionary and PDO mapping: :mod:`drivers.protocol.cia402` (the master loads the same
EDS). Positions in counts (``counts_per_unit`` per mm or deg), velocities in counts/s.

- NMT: boot-up message on start, then PRE-OPERATIONAL; PDOs run only in OPERATIONAL; reset
  node / communication sends a new boot-up. Heartbeat if 0x1017 > 0 (ms, real time).
- State machine (controlword 0x6040 -> statusword 0x6041) after CiA 402: switch on disabled,
  ready to switch on, switched on, operation enabled, quick stop active, fault. Fault reset is
  the rising edge of bit 7. Leaving operation enabled stops the axis (quick stop) and
  de-energises it.
- Profile position (0x6060 = 1): the rising edge of bit 4 takes 0x607A (bit 6 relative) with
  0x6081/0x6083/0x6084; the drive acknowledges with statusword bit 12 until bit 4 falls.
  Bit 5 set: the new set-point replaces the running move; clear: it is buffered and starts
  when the running move ends. Targets beyond the software limits (0x607D, the soft limits
  once homed) are clamped and bit 11 (internal limit) is set. Bit 8 halts. Bit 10 = target
  reached: at rest with the encoder within 0x6067 position window (counts) of the target for
  0x6068 position window time (ms); both start at the axis config's in-position window and
  time, and writing them changes the axis's check.
- Homing (0x6060 = 6): the rising edge of bit 4 searches the home switch (every method does;
  position 0 there). Statusword bit 12 (attained) and bit 10 only once homing has completed;
  bit 13 on a homing error; bit 4 falling during homing interrupts it (then bit 10 alone).
  Before the first start bits 10/12/13 are all clear.
- RPDO1 (transmission type 255) is applied on receipt, target before controlword; with a
  synchronous type (0..240) it is applied at the next SYNC. TPDOs with types 1..240 go out
  on every n-th SYNC, 254/255 when their data changes.
- Faults: an axis alarm (following error, overtravel, injected ``drive_alarm``, e-stop)
  enters FAULT, sets 0x603F/0x1001 and sends EMCY (code from ``cia402.emcy_code``, data
  byte 0 = the alarm code); a fault reset sends the EMCY error-reset message. While
  ``drive_silent``, the node receives nothing and sends nothing (EMCY waits).
- Heartbeat consumer (CiA 301): 0x1016:01 = producer node id << 16 | time (ms), 0 = off.
  Monitoring starts at the first heartbeat (0x700 + producer, 1 byte NMT state; a boot-up,
  state 0, is not a heartbeat) after the entry is written non-zero. No heartbeat within the
  time: alarm 0x85, quick stop at the axis's quick-stop deceleration, FAULT with EMCY and
  0x603F = 0x8130 (motion log stop kind "watchdog"). A fault reset is refused until that
  producer's heartbeat has been heard again; monitoring restarts at that heartbeat. The time
  is WALL time (``wall`` clock), not machine time: the master beats on its real clock
  whatever the sim's time scale. :meth:`Cia402Drive.check_watchdog` (the sim's tick) checks it.
"""

from __future__ import annotations

import struct
import threading
import time
from typing import Any

import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.protocol import cia402
from sim.faults import FaultBoard
from sim.motion import Axis, AxisLimitError, AxisNotReadyError
from sim.watchdog import CommWatchdog, WallClock

ALARM_COMM_TIMEOUT = 0x85  # the axis alarm of a communication watchdog (EMCY 0x8130)

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT = "FAULT"

_STATE_BITS = {
    NOT_READY: 0x00,
    SWITCH_ON_DISABLED: cia402.SW_SWITCH_ON_DISABLED,
    READY_TO_SWITCH_ON: 0x21 | cia402.SW_VOLTAGE_ENABLED,
    SWITCHED_ON: 0x23 | cia402.SW_VOLTAGE_ENABLED,
    OPERATION_ENABLED: 0x27 | cia402.SW_VOLTAGE_ENABLED,
    QUICK_STOP_ACTIVE: 0x07 | cia402.SW_VOLTAGE_ENABLED,
    FAULT: cia402.SW_FAULT,
}

ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0, 4, 5, 127
_NMT_COMMANDS = {1: NMT_OPERATIONAL, 2: NMT_STOPPED, 128: NMT_PRE_OPERATIONAL}
_RATE_OBJECTS = {(0x6081, 0), (0x6083, 0), (0x6084, 0), (0x6085, 0), (0x609A, 0),
                 (0x6099, 1), (0x6099, 2)}


class Cia402Drive:
    """One CiA 402 node on ``network`` driving ``axis``. Thread-safe; call :meth:`poll` often."""

    def __init__(
        self,
        axis: Axis,
        faults: FaultBoard,
        axis_name: str,
        node_id: int,
        counts_per_unit: float,
        network: canopen.Network,
        wall: WallClock = time.monotonic,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"CANopen node id must be 1..127, got {node_id}")
        if not counts_per_unit > 0:
            raise ValueError(f"counts_per_unit must be > 0, got {counts_per_unit}")
        self.axis = axis
        self.faults = faults
        self.axis_name = axis_name
        self.node_id = node_id
        self.scale = float(counts_per_unit)
        self.network = network
        self._lock = threading.RLock()
        self.node = canopen.LocalNode(node_id, cia402.build_object_dictionary(node_id))
        # the drive serves 0x1017 itself (NmtSlave would start its own heartbeat thread)
        self.node._write_callbacks = [self._on_write]
        self.node.add_read_callback(self._on_read)
        self.state = SWITCH_ON_DISABLED
        self.nmt_state = NMT_INITIALISING
        self._cw = 0
        self._ack = False
        self._buffered: tuple[float, float, float, float] | None = None
        self._halted = False
        self._internal_limit = False
        self._homing_requested = False
        self._homing_error = False
        self._homing_interrupted = False
        self._error_code = 0
        self._emcy_pending: list[tuple[int, int, bytes]] = []
        self._estop_seen = False
        self._sync_count = 0
        self._pending_rpdo: dict[int, bytes] = {}
        self._last_event_data: dict[int, bytes] = {}
        self._last_heartbeat = 0.0
        self._wall = wall
        self.heartbeat_watch = CommWatchdog(wall)
        self._hb_producer: int | None = None  # node id whose heartbeat is consumed
        self._init_parameters()
        axis.disable()  # energised only in OPERATION ENABLED
        network.add_node(self.node)
        sdo_rx = 0x600 + node_id
        network.unsubscribe(sdo_rx)
        network.subscribe(sdo_rx, self._on_sdo)
        network.unsubscribe(0, self.node.nmt.on_command)
        network.subscribe(0, self._on_nmt)
        network.subscribe(self._sync_cob_id(), self._on_sync)
        self._rpdo_cob_ids: list[int] = []
        self._subscribe_rpdos()

    # --- setup ------------------------------------------------------------------------------
    def _init_parameters(self) -> None:
        c = self.axis.config
        soft = (round(c.soft_min * self.scale), round(c.soft_max * self.scale))
        values = {
            (0x607D, 1): soft[0],
            (0x607D, 2): soft[1],
            (0x607F, 0): round(c.max_speed * self.scale),
            (0x6081, 0): round(c.max_speed / 4 * self.scale),
            (0x6083, 0): round(c.max_accel / 4 * self.scale),
            (0x6084, 0): round(c.max_accel / 4 * self.scale),
            (0x6085, 0): round(c.quick_stop_decel * self.scale),
            (0x6065, 0): round(c.following_window * self.scale),  # read-only: the config's
            (0x6067, 0): round(c.in_position_window * self.scale),
            (0x6068, 0): round(c.in_position_time * 1000.0),
            (0x6099, 1): round(c.home_speed * self.scale),
            (0x6099, 2): round(c.home_speed / 10 * self.scale),  # stored, not used
            (0x609A, 0): round(c.home_accel * self.scale),
        }
        for (index, sub), value in values.items():
            self._store(index, sub, value)

    def _od_var(self, index: int, subindex: int) -> ODVariable:
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, ODVariable) else obj[subindex]
        if not isinstance(var, ODVariable):
            raise KeyError(f"0x{index:04X}:{subindex}")
        return var

    def _store(self, index: int, subindex: int, value: int) -> None:
        var = self._od_var(index, subindex)
        self.node.data_store.setdefault(index, {})[subindex] = var.encode_raw(value)

    def _raw(self, index: int, subindex: int = 0) -> int:
        var = self._od_var(index, subindex)
        value = var.decode_raw(self.node.get_data(index, subindex))
        return int(value)

    def _sync_cob_id(self) -> int:
        return self._raw(0x1005) & 0x7FF

    def _subscribe_rpdos(self) -> None:
        for cob in self._rpdo_cob_ids:
            self.network.unsubscribe(cob, self._on_rpdo)
        self._rpdo_cob_ids = []
        for com in cia402.RPDO_COM:
            cob = self._raw(com, 1)
            if not cob & 0x80000000:
                self._rpdo_cob_ids.append(cob & 0x7FF)
                self.network.subscribe(cob & 0x7FF, self._on_rpdo)

    def start(self) -> None:
        """Send the boot-up message and enter PRE-OPERATIONAL."""
        with self._lock:
            self._boot()

    def _boot(self) -> None:
        self.nmt_state = NMT_PRE_OPERATIONAL
        if not self.faults.drive_silent(self.axis_name):
            self.network.send_message(0x700 + self.node_id, bytes([0]))

    def close(self) -> None:
        """Leave the network."""
        with self._lock:
            for cob in self._rpdo_cob_ids:
                self.network.unsubscribe(cob, self._on_rpdo)
            self.network.unsubscribe(self._sync_cob_id(), self._on_sync)
            self.network.unsubscribe(0, self._on_nmt)
            self.network.unsubscribe(0x600 + self.node_id, self._on_sdo)
            self._consume_heartbeat(None, 0)
            # not ``del network[id]``: that unsubscribes the handlers replaced in __init__
            if self.network.nodes.get(self.node_id) is self.node:
                self.network.nodes.pop(self.node_id)

    # --- helpers ----------------------------------------------------------------------------
    def _now(self) -> float:
        return self.axis.clock.now()

    def _counts(self, units: float) -> int:
        value = round(units * self.scale)
        return max(-(1 << 31), min((1 << 31) - 1, value))

    def _silent(self) -> bool:
        return self.faults.drive_silent(self.axis_name)

    @property
    def mode(self) -> int:
        return self._raw(0x6060)

    # --- the object dictionary's live values ------------------------------------------------
    def statusword(self) -> int:
        with self._lock:
            self._process()
            t = self._now()
            word = _STATE_BITS[self.state] | cia402.SW_REMOTE
            moving = self.axis.is_moving(t)
            if self.mode == cia402.MODE_HOMING:
                if self.axis.homing:
                    pass
                elif self._homing_error:
                    word |= cia402.SW_FOLLOWING_ERROR
                    if not moving:
                        word |= cia402.SW_TARGET_REACHED
                elif self.axis.homed:
                    word |= cia402.SW_SET_POINT_ACK | cia402.SW_TARGET_REACHED
                elif self._homing_interrupted and not moving:
                    word |= cia402.SW_TARGET_REACHED  # interrupted
                # not started yet: bits 10/12/13 clear, which a master polling a TPDO taken
                # just before its start command reads as "in progress", not "interrupted"
            else:
                if self._ack:
                    word |= cia402.SW_SET_POINT_ACK
                if not moving and self._buffered is None and (
                    self._halted or self.axis.in_position(t)
                ):
                    word |= cia402.SW_TARGET_REACHED
                if self._internal_limit:
                    word |= cia402.SW_INTERNAL_LIMIT
            if self.axis.alarm == 0x10:
                word |= cia402.SW_FOLLOWING_ERROR
            return word

    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        with self._lock:
            t = self._now()
            if index == 0x6041:
                return self.statusword()
            if index == 0x6064:
                return self._counts(self.axis.drive_position(t))
            if index == 0x6062:
                return self._counts(self.axis.command_position(t))
            if index == 0x606C:
                return self._counts(self.axis.velocity(t))
            if index == 0x60F4:
                return self._counts(self.axis.command_position(t) - self.axis.drive_position(t))
            if index == 0x6061:
                return self.mode
            if index == 0x603F:
                return self._error_code
            if index == 0x1001:
                return 0x01 if self._error_code else 0x00
            return None

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        with self._lock:
            decoded = od.decode_raw(data)
            if not isinstance(decoded, int):
                return
            value = decoded
            if index == 0x6060 and value not in cia402.SUPPORTED_MODES:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if (index, subindex) in _RATE_OBJECTS:
                if value <= 0:
                    raise SdoAbortedError(ABORT_VALUE_LOW)
                if index == 0x6081 and value > self._raw(0x607F):
                    raise SdoAbortedError(ABORT_VALUE_HIGH)
            if index == 0x1005:
                self.network.unsubscribe(self._sync_cob_id(), self._on_sync)
                self.network.subscribe(int(value) & 0x7FF, self._on_sync)
            if index == 0x6040:
                self._controlword(int(value))
            if index == 0x6067:
                self.axis.set_in_position(window=value / self.scale)
            if index == 0x6068:
                self.axis.set_in_position(time_s=value / 1000.0)
            if index in cia402.RPDO_COM and subindex == 1:
                self._store(index, subindex, int(value))
                self._subscribe_rpdos()
            if index == 0x1016 and subindex == 1:
                producer, time_ms = cia402.split_consumer_heartbeat(int(value))
                if time_ms and not 1 <= producer <= 127:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self._consume_heartbeat(producer if time_ms else None, time_ms)

    # --- heartbeat consumer -----------------------------------------------------------------
    def _consume_heartbeat(self, producer: int | None, time_ms: int) -> None:
        if self._hb_producer is not None:
            self.network.unsubscribe(0x700 + self._hb_producer, self._on_heartbeat)
        self._hb_producer = producer
        self.heartbeat_watch.set_time(time_ms / 1000.0 if producer is not None else 0.0)
        if producer is not None:
            self.network.subscribe(0x700 + producer, self._on_heartbeat)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._silent() or len(data) < 1 or data[0] == NMT_INITIALISING:
                return
            self.heartbeat_watch.kick()

    def check_watchdog(self) -> None:
        """Trip the heartbeat consumer if its producer has been silent too long (the sim's
        tick calls this; the FAULT and its EMCY follow at once)."""
        with self._lock:
            if self.heartbeat_watch.expired():
                ms = round(self.heartbeat_watch.time * 1000)
                self.axis.raise_alarm(ALARM_COMM_TIMEOUT, "watchdog",
                                      f"heartbeat of node {self._hb_producer} missing for "
                                      f"{ms} ms")
                self._process()
                self._flush_emcy()

    # --- CAN services -----------------------------------------------------------------------
    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._silent():
                return
            self.node.sdo.on_request(can_id, data, timestamp)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        with self._lock:
            if target not in (0, self.node_id) or self._silent():
                return
            if command in (129, 130):
                self._boot()
            elif command in _NMT_COMMANDS:
                self.nmt_state = _NMT_COMMANDS[command]

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._silent() or self.nmt_state != NMT_OPERATIONAL:
                return
            for com, mapping in zip(cia402.RPDO_COM, cia402.RPDO_MAP, strict=True):
                cob = self._raw(com, 1)
                if cob & 0x80000000 or (cob & 0x7FF) != can_id:
                    continue
                if self._raw(com, 2) <= 240:
                    self._pending_rpdo[mapping] = bytes(data)
                else:
                    self._apply_rpdo(mapping, bytes(data))

    def _apply_rpdo(self, mapping: int, data: bytes) -> None:
        writes: list[tuple[int, int, bytes]] = []
        offset = 0
        for sub in range(1, self._raw(mapping, 0) + 1):
            entry = self._raw(mapping, sub)
            index, subindex, size = entry >> 16, (entry >> 8) & 0xFF, (entry & 0xFF) // 8
            if offset + size > len(data):
                return  # short PDO: a real drive ignores it
            writes.append((index, subindex, data[offset:offset + size]))
            offset += size
        writes.sort(key=lambda w: w[0] == 0x6040)  # controlword last
        for index, subindex, chunk in writes:
            try:
                self.node.set_data(index, subindex, chunk)
            except SdoAbortedError:
                continue

    def _tpdo_data(self, mapping: int) -> bytes:
        out = b""
        for sub in range(1, self._raw(mapping, 0) + 1):
            entry = self._raw(mapping, sub)
            index, subindex, size = entry >> 16, (entry >> 8) & 0xFF, (entry & 0xFF) // 8
            out += self.node.get_data(index, subindex)[:size]
        return out

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._silent():
                return
            self._process()
            if self.nmt_state != NMT_OPERATIONAL:
                return
            for mapping, chunk in list(self._pending_rpdo.items()):
                self._apply_rpdo(mapping, chunk)
            self._pending_rpdo.clear()
            self._sync_count += 1
            for com, mapping in zip(cia402.TPDO_COM, cia402.TPDO_MAP, strict=True):
                cob = self._raw(com, 1)
                ttype = self._raw(com, 2)
                if cob & 0x80000000 or not 1 <= ttype <= 240:
                    continue
                if self._sync_count % ttype == 0:
                    self.network.send_message(cob & 0x7FF, self._tpdo_data(mapping))

    def _send_event_tpdos(self) -> None:
        for com, mapping in zip(cia402.TPDO_COM, cia402.TPDO_MAP, strict=True):
            cob = self._raw(com, 1)
            if cob & 0x80000000 or self._raw(com, 2) < 254:
                continue
            data = self._tpdo_data(mapping)
            if self._last_event_data.get(com) != data:
                self._last_event_data[com] = data
                self.network.send_message(cob & 0x7FF, data)

    # --- state machine ----------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        prev, self._cw = self._cw, cw
        rising, falling = cw & ~prev, prev & ~cw
        self._process()
        if self.state == FAULT:
            if (rising & cia402.CW_FAULT_RESET and self.heartbeat_watch.heard_since_trip()
                    and self.axis.reset_alarm()):
                self.state = SWITCH_ON_DISABLED
                self._error_code = 0
                self._homing_error = False
                self._emcy(0, 0, b"")
            return
        low = cw & 0x0F
        enable_voltage = bool(cw & cia402.CW_ENABLE_VOLTAGE)
        quick_stop = not cw & cia402.CW_QUICK_STOP
        was_enabled = self.state == OPERATION_ENABLED
        was_energised = self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)
        if not enable_voltage:
            if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED,
                              QUICK_STOP_ACTIVE):
                self.state = SWITCH_ON_DISABLED
        elif quick_stop:
            if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON):
                self.state = SWITCH_ON_DISABLED
            elif self.state == OPERATION_ENABLED:
                self.state = QUICK_STOP_ACTIVE
                self.axis.quick_stop(self._raw(0x6085) / self.scale)
        elif low & 0x07 == 0x06:
            if self.state in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
                self.state = READY_TO_SWITCH_ON
        elif low == 0x07:
            if self.state in (READY_TO_SWITCH_ON, OPERATION_ENABLED):
                self.state = SWITCHED_ON
        elif low == 0x0F and self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, QUICK_STOP_ACTIVE):
            self.state = OPERATION_ENABLED
        if was_energised and self.state not in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
            self.axis.disable()
            self._buffered = None
        if self.state == OPERATION_ENABLED and not was_enabled:
            self.axis.enable()
            self._halted = False
        if self.state != OPERATION_ENABLED:
            self._ack = False
            return
        if rising & cia402.CW_HALT:
            self._halted = True
            self._buffered = None
            self.axis.stop(self._raw(0x6084) / self.scale)
        if falling & cia402.CW_HALT:
            self._halted = False
        if self.mode == cia402.MODE_HOMING:
            self._homing_bits(rising, falling)
        else:
            self._set_point_bits(cw, rising, falling)

    def _homing_bits(self, rising: int, falling: int) -> None:
        if rising & cia402.CW_NEW_SET_POINT and not self._halted:
            self._homing_error = False
            self._homing_interrupted = False
            try:
                self.axis.home(self._raw(0x6099, 1) / self.scale, self._raw(0x609A) / self.scale)
                self._homing_requested = True
            except (AxisNotReadyError, AxisLimitError):
                self._homing_error = True
        elif falling & cia402.CW_NEW_SET_POINT and self.axis.homing:
            self.axis.stop()
            self._homing_requested = False
            self._homing_interrupted = True

    def _set_point_bits(self, cw: int, rising: int, falling: int) -> None:
        if falling & cia402.CW_NEW_SET_POINT:
            self._ack = False
        if not rising & cia402.CW_NEW_SET_POINT or self._halted:
            return
        t = self._now()
        target = self._raw(0x607A) / self.scale
        if cw & cia402.CW_RELATIVE:
            base = self.axis.target if self.axis.target is not None \
                else self.axis.command_position(t)
            target += base
        self._internal_limit = False
        if self.axis.homed:
            lo, hi = self._raw(0x607D, 1) / self.scale, self._raw(0x607D, 2) / self.scale
            if not lo <= target <= hi:
                target = min(max(target, lo), hi)
                self._internal_limit = True
        rates = (self._raw(0x6081) / self.scale, self._raw(0x6083) / self.scale,
                 self._raw(0x6084) / self.scale)
        if cw & cia402.CW_CHANGE_IMMEDIATELY or not self.axis.is_moving(t):
            self._start_move(target, *rates)
        else:
            self._buffered = (target, *rates)
        self._ack = True

    def _start_move(self, target: float, v: float, a: float, d: float) -> None:
        self._buffered = None
        try:
            self.axis.move_to(target, v, a, d)
        except (AxisNotReadyError, AxisLimitError):
            self._internal_limit = True

    # --- time and faults --------------------------------------------------------------------
    def _emcy(self, code: int, alarm: int, extra: bytes) -> None:
        payload = (bytes([alarm & 0xFF]) + extra).ljust(5, b"\0")[:5]
        self._emcy_pending.append((code, 0x01 if code else 0x00, payload))
        self._flush_emcy()

    def _flush_emcy(self) -> None:
        if self._silent():
            return
        while self._emcy_pending:
            code, register, payload = self._emcy_pending.pop(0)
            self.network.send_message(0x80 + self.node_id,
                                      struct.pack("<HB5s", code, register, payload))

    def _process(self) -> None:
        """Apply axis events, injected alarms and the e-stop; enter FAULT on an alarm."""
        self.axis.update()
        code = self.faults.take_drive_alarm(self.axis_name)
        if code is not None:
            self.axis.raise_alarm(code)
        estop = self.faults.estop
        if estop or self._estop_seen:
            self.axis.hold_estop(estop)
        self._estop_seen = estop
        if self.axis.alarm and self.state != FAULT:
            was_enabled = self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)
            self.state = FAULT
            self._ack = False
            self._buffered = None
            if self.axis.homing or (self._homing_requested and not self.axis.homed):
                self._homing_error = True
            self._error_code = cia402.emcy_code(self.axis.alarm)
            if was_enabled:
                self.axis.disable()
            self._emcy(self._error_code, self.axis.alarm, b"")
        if self._buffered is not None and not self.axis.is_moving(self._now()):
            self._start_move(*self._buffered)
        if self._homing_requested and not self.axis.homing:
            self._homing_requested = False
            if not self.axis.homed:
                self._homing_error = True

    def poll(self) -> None:
        """Call every few ms: faults, EMCY, event-driven TPDOs and the heartbeat."""
        with self._lock:
            self._process()
            if self._silent():
                return
            self._flush_emcy()
            if self.nmt_state == NMT_OPERATIONAL:
                self._send_event_tpdos()
            period_ms = self._raw(0x1017)
            now = self._wall()
            if period_ms and now - self._last_heartbeat >= period_ms / 1000.0:
                self._last_heartbeat = now
                self.network.send_message(0x700 + self.node_id, bytes([self.nmt_state]))

    def status(self) -> dict[str, Any]:
        """Plain-data summary for the control endpoint."""
        with self._lock:
            sw = self.statusword()
            t = self._now()
            s = self.axis.status(t)
            return {
                "bus": "canopen",
                "node": self.node_id,
                "nmt": self.nmt_state,
                "state": self.state,
                "statusword": sw,
                "mode": self.mode,
                "position": s.position,
                "drive_position": s.drive_position,
                "velocity": s.velocity,
                "homed": s.homed,
                "homing": s.homing,
                "moving": s.moving,
                "alarm": s.alarm,
                "heartbeat_consumer": {
                    "producer": self._hb_producer,
                    "time_s": self.heartbeat_watch.time,
                    "monitoring": self.heartbeat_watch.monitoring,
                    "tripped": not self.heartbeat_watch.heard_since_trip(),
                },
            }
