"""Drive logic of a simulated Oriental-Motor-AZ-style drive on its holding-register image.

Transport-free: :meth:`AzDrive.handle` takes one Modbus request (function code, address,
count, values) and returns the words to answer, or an exception code; the Modbus servers in
``sim/modbus_server.py`` call it for TCP and RTU alike, so both see one drive.

Register map: :data:`drivers.protocol.az_map.ORIENTAL_AZ` (32-bit values, upper word first).
Positions are in drive steps (``counts_per_unit`` steps per mm or deg), speeds in Hz
(steps/s), rates in Hz/s (steps/s^2).

Behaviour (what a real AZ does, as far as the sim models it):

- Writing ``trigger`` = 1 applies the direct data and starts; so does a rising START bit in
  ``input_command``. A start while moving replaces the move (direct data operation).
- ZHOME (rising) starts return-to-home; HOME-END is set only when it completes. STOP
  (rising) decelerates to rest; FREE (level) de-energises while set; ALM-RST (rising)
  clears the alarm if its cause is gone (an e-stop still held keeps alarm 0x68).
- READY: energised, no alarm, not moving. MOVE while moving; IN-POS at rest on target;
  SYS-BSY while homing; ALM-A in alarm.
- Exceptions: 0x02 address outside the map or write to a read-only register (pymodbus checks
  these from the SimData layout); 0x03 value out of range: unknown operation type, speed /
  rate <= 0, operating current > 1000, target beyond the hard limits once homed; 0x04 start or
  ZHOME in alarm, while de-energised (FREE) or homing.
- Faults from :class:`sim.faults.FaultBoard`: ``take_drive_alarm`` (enters alarm),
  ``drive_silent`` (no reply at all: :class:`DriveSilentError`), ``take_modbus_exception``
  (the next request gets that code), e-stop (alarm 0x68 while pressed).
- Communication timeout (``comm_timeout``, ms, 0 = off): once written non-zero, every request
  the drive receives (any function, read or write) restarts the timer; a silence longer
  than the time raises alarm 0x85 and stops at once at the axis's quick-stop deceleration
  (motion log stop kind "watchdog"); ALM-RST clears it. The time is WALL time (``wall``
  clock), not machine time: the master polls on its real clock whatever the sim's time
  scale. :meth:`AzDrive.check_watchdog` (the sim's tick) checks it, so it trips with no
  request at all.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ, RegisterMap, join32, split32
from sim.faults import FaultBoard
from sim.motion import Axis, AxisLimitError, AxisNotReadyError
from sim.watchdog import CommWatchdog, WallClock

READ_FUNCTIONS = frozenset({3, 4})
WRITE_FUNCTIONS = frozenset({6, 16, 23})


class DriveSilentError(Exception):
    """Raised by :meth:`AzDrive.handle` while the drive must not answer at all."""


def _clamp_words(value: int, signed: bool) -> tuple[int, int]:
    lo, hi = (-(1 << 31), (1 << 31) - 1) if signed else (0, (1 << 32) - 1)
    return split32(max(lo, min(hi, value)), signed)


class AzDrive:
    """One AZ-style drive on one axis. Thread-safe."""

    def __init__(
        self,
        axis: Axis,
        faults: FaultBoard,
        axis_name: str,
        counts_per_unit: float,
        register_map: RegisterMap = ORIENTAL_AZ,
        wall: WallClock = time.monotonic,
    ) -> None:
        if not counts_per_unit > 0:
            raise ValueError(f"counts_per_unit must be > 0, got {counts_per_unit}")
        self.axis = axis
        self.faults = faults
        self.axis_name = axis_name
        self.scale = float(counts_per_unit)
        self.map = register_map
        self._roles = register_map.roles()
        self._role_at = {a: role for role, reg in self._roles.items() for a in reg.addresses}
        self._lock = threading.RLock()
        self._words: dict[int, int] = {}
        self._input = 0
        self._estop_seen = False
        self._stop_held = False
        self.comm_watch = CommWatchdog(wall)
        c = axis.config
        defaults = {
            "operation_data_number": 0,
            "operation_type": az_map.OPERATION_ABSOLUTE,
            "target_position": 0,
            "speed": round(c.max_speed / 4 * self.scale),
            "acceleration": round(c.max_accel / 4 * self.scale),
            "deceleration": round(c.max_accel / 4 * self.scale),
            "operating_current": 1000,
            "trigger": 0,
            "input_command": 0,
        }
        for role, value in defaults.items():
            self._store(role, value)

    # --- image ------------------------------------------------------------------------------
    def _reg(self, role: str) -> az_map.Register:
        return self._roles[role]

    def _store(self, role: str, value: int) -> None:
        reg = self._reg(role)
        hi, lo = _clamp_words(value, reg.signed)
        self._words[reg.address], self._words[reg.address + 1] = hi, lo

    def _value(self, role: str) -> int:
        reg = self._reg(role)
        return join32(self._words.get(reg.address, 0), self._words.get(reg.address + 1, 0),
                      reg.signed)

    def _counts(self, units: float) -> int:
        return round(units * self.scale)

    def output_status(self) -> int:
        """Lower word of ``output_status`` now."""
        a = self.axis
        t = a.clock.now()
        bits = 0
        if a.homed:
            bits |= az_map.OUTPUT_HOME_END
        moving = a.is_moving(t)
        if a.enabled and not a.alarm and not moving and not a.homing:
            bits |= az_map.OUTPUT_READY
        if a.alarm:
            bits |= az_map.OUTPUT_ALM_A
        if a.homing:
            bits |= az_map.OUTPUT_SYS_BSY
        if moving:
            bits |= az_map.OUTPUT_MOVE
        if not moving and not a.alarm and a.in_position(t):
            bits |= az_map.OUTPUT_IN_POS
        return bits

    def _live(self, role: str, t: float) -> int | None:
        """Value of a read-only (live) role at time ``t``; None for a stored role."""
        a = self.axis
        if role == "output_status":
            return self.output_status()
        if role == "present_alarm":
            return a.alarm
        if role == "command_position":
            return self._counts(a.command_position(t))
        if role == "feedback_position":
            return self._counts(a.drive_position(t))
        if role == "feedback_speed":
            return self._counts(a.velocity(t))
        return None

    def read(self, address: int, count: int) -> list[int]:
        """The words at ``address``.. now (addresses outside the map read 0)."""
        with self._lock:
            self.poll()
            t = self.axis.clock.now()
            out: list[int] = []
            cache: dict[str, tuple[int, int]] = {}
            for addr in range(address, address + count):
                role = self._role_at.get(addr)
                if role is None:
                    out.append(0)
                    continue
                reg = self._roles[role]
                if role not in cache:
                    value = self._live(role, t)
                    cache[role] = (
                        (self._words.get(reg.address, 0), self._words.get(reg.address + 1, 0))
                        if value is None else _clamp_words(value, reg.signed)
                    )
                out.append(cache[role][addr - reg.address])
            return out

    def live_words(self) -> dict[int, int]:
        """Every register word of the map with its value now (address -> word)."""
        with self._lock:
            addresses = sorted(self._role_at)
            words = self.read(addresses[0], addresses[-1] - addresses[0] + 1)
            return {a: words[a - addresses[0]] for a in addresses}

    # --- faults -----------------------------------------------------------------------------
    def poll(self) -> None:
        """Apply timed axis events, injected alarms and the e-stop input (call often)."""
        with self._lock:
            self.axis.update()
            code = self.faults.take_drive_alarm(self.axis_name)
            if code is not None:
                self.axis.raise_alarm(code)
            estop = self.faults.estop
            if estop or self._estop_seen:
                self.axis.hold_estop(estop)
            self._estop_seen = estop

    def check_watchdog(self) -> None:
        """Alarm 0x85 if no request came within ``comm_timeout`` (the sim's tick calls this,
        so it trips with no request at all)."""
        with self._lock:
            if self.comm_watch.expired():
                ms = round(self.comm_watch.time * 1000)
                self.axis.raise_alarm(az_map.ALARM_COMM_TIMEOUT, "watchdog",
                                      f"no Modbus request for {ms} ms")

    # --- requests ---------------------------------------------------------------------------
    def handle(
        self, function_code: int, address: int, count: int, values: Sequence[int] | None
    ) -> list[int] | int | None:
        """Serve one request: words for a read, None for a write done, or an exception code.

        Raises DriveSilentError while the drive is silenced by the fault board. Addresses
        outside the map are the transport's job (pymodbus answers 0x02 for them).
        """
        with self._lock:
            if self.faults.drive_silent(self.axis_name):
                raise DriveSilentError(self.axis_name)
            try:
                code = self.faults.take_modbus_exception(self.axis_name)
                if code is not None:
                    return code
                if values is None:
                    return self.read(address, count)
                return self.write(address, list(values))
            finally:
                self.comm_watch.kick()  # the request was received, whatever its answer

    def write(self, address: int, values: list[int]) -> int | None:
        """Store written words and act on them; returns an exception code or None."""
        with self._lock:
            self.poll()
            for i in range(len(values)):
                role = self._role_at.get(address + i)
                if role is None or not self._reg(role).writable:
                    return az_map.EXC_ILLEGAL_ADDRESS
            for i, word in enumerate(values):
                self._words[address + i] = word & 0xFFFF
            touched = {self._role_at.get(address + i) for i in range(len(values))}
            if "comm_timeout" in touched:
                self.comm_watch.set_time(self._value("comm_timeout") / 1000.0)
            if "operation_type" in touched and self._value("operation_type") not in (
                az_map.OPERATION_ABSOLUTE, az_map.OPERATION_INCREMENTAL,
                az_map.OPERATION_CONTINUOUS,
            ):
                return az_map.EXC_ILLEGAL_VALUE
            if "operating_current" in touched and not 0 <= self._value("operating_current") <= 1000:
                return az_map.EXC_ILLEGAL_VALUE
            result: int | None = None
            if "input_command" in touched:
                result = self._input_command(self._value("input_command") & 0xFFFF)
            if result is None and "trigger" in touched:
                if self._value("trigger") == az_map.TRIGGER_START_ALL:
                    result = self._start()
                self._store("trigger", 0)
            return result

    def _input_command(self, bits: int) -> int | None:
        rising = bits & ~self._input
        self._input = bits
        if bits & az_map.INPUT_FREE:
            if self.axis.enabled:
                self.axis.disable()
        elif not self.axis.enabled:
            self.axis.enable()
        if rising & az_map.INPUT_ALM_RST:
            self.axis.reset_alarm()
        if rising & az_map.INPUT_STOP:
            self.axis.stop(self._rate("deceleration"))
        if rising & az_map.INPUT_ZHOME:
            try:
                self.axis.home()
            except AxisNotReadyError:
                return az_map.EXC_DEVICE_FAILURE
        if rising & az_map.INPUT_START:
            return self._start()
        return None

    def _rate(self, role: str) -> float:
        return self._value(role) / self.scale

    def _start(self) -> int | None:
        op = self._value("operation_type")
        speed, acc, dec = (self._value(r) for r in ("speed", "acceleration", "deceleration"))
        if speed <= 0 or acc <= 0 or dec <= 0:
            return az_map.EXC_ILLEGAL_VALUE
        t = self.axis.clock.now()
        target_counts = self._value("target_position")
        if op == az_map.OPERATION_ABSOLUTE:
            target = target_counts / self.scale
        elif op == az_map.OPERATION_INCREMENTAL:
            base = self.axis.target if self.axis.is_moving(t) and self.axis.target is not None \
                else self.axis.command_position(t)
            target = base + target_counts / self.scale
        elif op == az_map.OPERATION_CONTINUOUS:
            target = self._continuous_target(target_counts)
        else:
            return az_map.EXC_ILLEGAL_VALUE
        try:
            self.axis.move_to(target, speed / self.scale, acc / self.scale, dec / self.scale)
        except AxisNotReadyError:
            return az_map.EXC_DEVICE_FAILURE
        except AxisLimitError:
            return az_map.EXC_ILLEGAL_VALUE
        return None

    def _continuous_target(self, direction: int) -> float:
        """Continuous operation runs toward a limit (sign of ``target_position``): it ends at
        the soft limit once homed (stopping there), else it runs into the hard limit."""
        c = self.axis.config
        positive = direction >= 0
        if self.axis.homed:
            return c.soft_max if positive else c.soft_min
        offset = self.axis.position(self.axis.clock.now()) - self.axis.drive_position(
            self.axis.clock.now())
        return (c.hard_max + 1.0 if positive else c.hard_min - 1.0) - offset

    def status(self) -> dict[str, object]:
        """Plain-data summary for the control endpoint."""
        with self._lock:
            self.poll()
            t = self.axis.clock.now()
            s = self.axis.status(t)
            return {
                "bus": "modbus",
                "position": s.position,
                "drive_position": s.drive_position,
                "velocity": s.velocity,
                "homed": s.homed,
                "homing": s.homing,
                "enabled": s.enabled,
                "moving": s.moving,
                "alarm": s.alarm,
                "output_status": self.output_status(),
                "comm_timeout_s": self.comm_watch.time,
                "comm_watch_monitoring": self.comm_watch.monitoring,
            }
