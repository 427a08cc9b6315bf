"""A Modbus drive axis driven through a register map (default: Oriental AZ direct data).

The register map is data (:class:`drivers.protocol.az_map.RegisterMap`); this module reads and
writes by role. A move is one function-16 write of the direct-data block (operation data
number .. trigger) when those registers are contiguous, so the drive gets the whole move, or
nothing. Input-command bits act on their rising edge: each command is a pulse (bit, then 0),
with FREE kept as the level that de-energises the motor. A stop pulse is an urgent request on
the link: it waits at most for the one request in flight, never for another thread's polling.

Communication watchdog: with ``watchdog_s`` > 0, :meth:`ModbusAxis.connect` writes it (in ms)
to the drive's ``comm_timeout`` register; the drive then alarms (AZ: 0x85, RS-485
communication timeout) when no request reaches it for that long. A
:class:`drivers.modbus_link.KeepAlive` calling :meth:`ModbusAxis.keep_alive` keeps an idle
drive inside it. :meth:`ModbusAxis.close` switches the watchdog off again (0).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import time
from collections.abc import Callable, Iterable, Iterator

from drivers.axis import Axis, DriveState
from drivers.errors import DriveAlarm, DriverConfigError, DriverError, ModbusExceptionError
from drivers.modbus_link import RegisterLink
from drivers.protocol.az_map import (
    INPUT_ALM_RST,
    INPUT_FREE,
    INPUT_STOP,
    INPUT_ZHOME,
    OPERATION_ABSOLUTE,
    ORIENTAL_AZ,
    OUTPUT_ALM_A,
    OUTPUT_HOME_END,
    OUTPUT_IN_POS,
    OUTPUT_MOVE,
    TRIGGER_START_ALL,
    Register,
    RegisterMap,
    alarm_text,
    join32,
    split32,
)

STATUS_ROLES = ("input_command", "output_status", "present_alarm", "feedback_position")
KEEP_ALIVE_ROLES = ("input_command", "output_status", "present_alarm")  # one request
COMM_TIMEOUT_ROLE = "comm_timeout"

log = logging.getLogger(__name__)


class ModbusAxis(Axis):
    """One Modbus drive (``device_id``) on a shared :class:`RegisterLink`.

    ``operating_current`` is in 0.1 % (1000 = 100 %). ``watchdog_s`` (s, 0 = off, at most
    65.535) is the drive's communication timeout, written by :meth:`connect`. Other keywords
    as :class:`Axis`.
    """

    def __init__(
        self,
        name: str,
        link: RegisterLink,
        device_id: int,
        *,
        unit: str,
        scale: float,
        default_velocity: float,
        default_accel: float,
        register_map: RegisterMap = ORIENTAL_AZ,
        operating_current: int = 1000,
        watchdog_s: float = 0.0,
        tolerance: float = 0.001,
        poll_interval: float = 0.002,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(name, unit, scale, default_velocity=default_velocity,
                         default_accel=default_accel, tolerance=tolerance,
                         poll_interval=poll_interval, clock=clock, sleep=sleep)
        if not 1 <= device_id <= 247:
            raise ValueError(f"axis {name}: Modbus device id must be 1..247, got {device_id}")
        if not 0.0 <= watchdog_s <= 65.535:
            raise DriverConfigError(f"drivers.axes.{name}.watchdog_s",
                                    f"must be 0 (off) .. 65.535 s, got {watchdog_s}")
        self.link = link
        self.device_id = device_id
        self.map = register_map
        self.operating_current = operating_current
        self.watchdog_s = float(watchdog_s)
        self._level = 0  # input-command bits held high (FREE when disabled)
        self._watchdog_written = False
        self._stops = 0  # stops sent so far: a move started before the latest one is void

    # --- register access by role ------------------------------------------------------------
    def _what(self, role: str) -> str:
        reg: Register = getattr(self.map, role)
        return f"{role}@0x{reg.address:04X}"

    def read_roles(self, roles: Iterable[str], *, single_try: bool = False) -> dict[str, int]:
        """Read registers by role, one request per contiguous run of addresses
        (``single_try``: without retries)."""
        regs = sorted(((role, getattr(self.map, role)) for role in roles),
                      key=lambda item: item[1].address)
        runs: list[list[tuple[str, Register]]] = []
        for role, reg in regs:
            if runs and runs[-1][-1][1].address + runs[-1][-1][1].words == reg.address:
                runs[-1].append((role, reg))
            else:
                runs.append([(role, reg)])
        values: dict[str, int] = {}
        for run in runs:
            start = run[0][1].address
            count = run[-1][1].address + run[-1][1].words - start
            what = "+".join(self._what(role) for role, _ in run)
            words = self.link.read_registers(self.device_id, start, count, what, self.name,
                                             single_try=single_try)
            for role, reg in run:
                part = words[reg.address - start: reg.address - start + reg.words]
                values[role] = join32(part[0], part[1], reg.signed) if reg.words == 2 else part[0]
        return values

    def write_role(self, role: str, value: int, *, urgent: bool = False,
                   skip_if: Callable[[], bool] | None = None) -> None:
        """Write one register (pair) by role (``urgent``, ``skip_if``: see
        :meth:`drivers.modbus_link.ModbusLink.write_registers`)."""
        reg: Register = getattr(self.map, role)
        words = list(split32(value, reg.signed)) if reg.words == 2 else [value & 0xFFFF]
        self.link.write_registers(self.device_id, reg.address, words, self._what(role), self.name,
                                  urgent=urgent, skip_if=skip_if)

    def _pulse(self, bit: int, urgent: bool = False) -> None:
        self.write_role("input_command", self._level | bit, urgent=urgent)
        self.write_role("input_command", self._level, urgent=urgent)

    # --- connection and watchdog ------------------------------------------------------------
    def connect(self) -> None:
        """Check the drive answers and, with ``watchdog_s`` > 0, write its communication
        timeout (ms) to ``comm_timeout``."""
        if self.watchdog_s > 0:
            self.write_role(COMM_TIMEOUT_ROLE, round(self.watchdog_s * 1000))
            self._watchdog_written = True
        self.read_roles(KEEP_ALIVE_ROLES)

    def keep_alive(self) -> None:
        """One status read, one try (a request that resets the drive's communication timer)."""
        self.read_roles(KEEP_ALIVE_ROLES, single_try=True)

    def _close(self) -> None:
        """Switch the drive's watchdog off again (best effort: a failure is logged)."""
        if self._watchdog_written:
            self._watchdog_written = False
            try:
                self.write_role(COMM_TIMEOUT_ROLE, 0)
            except DriverError as exc:
                log.warning("axis %s: could not switch the communication watchdog off: %s",
                            self.name, exc)

    # --- hooks ------------------------------------------------------------------------------
    def _enable(self) -> None:
        self._level = 0
        self.write_role("input_command", self._level)

    def _disable(self) -> None:
        self._level = INPUT_FREE
        self.write_role("input_command", self._level)

    def _start_homing(self) -> None:
        self._pulse(INPUT_ZHOME)

    def _start_move(self, target: int, velocity: int, accel: int) -> None:
        stops = self._stops

        def overtaken() -> bool:
            return self._stops != stops

        values = {
            "operation_data_number": 0,
            "operation_type": OPERATION_ABSOLUTE,
            "target_position": target,
            "speed": velocity,
            "acceleration": accel,
            "deceleration": accel,
            "operating_current": self.operating_current,
            "trigger": TRIGGER_START_ALL,
        }
        roles = sorted(self.map.direct_data_roles, key=lambda r: getattr(self.map, r).address)
        regs = [getattr(self.map, r) for r in roles]
        contiguous = all(a.address + a.words == b.address for a, b in itertools.pairwise(regs))
        if contiguous and roles[-1] == "trigger":
            words: list[int] = []
            for role, reg in zip(roles, regs, strict=True):
                words.extend(split32(values[role], reg.signed) if reg.words == 2
                             else [values[role] & 0xFFFF])
            what = f"direct data {self._what(roles[0])}..{self._what(roles[-1])}"
            with self._alarm_behind_refusal():
                self.link.write_registers(self.device_id, regs[0].address, words, what,
                                          self.name, skip_if=overtaken)
        else:
            with self._alarm_behind_refusal():
                for role in [r for r in roles if r != "trigger"] + ["trigger"]:
                    self.write_role(role, values[role], skip_if=overtaken)

    @contextlib.contextmanager
    def _alarm_behind_refusal(self) -> Iterator[None]:
        """A drive in alarm refuses a start with exception 4: raise its DriveAlarm, naming the
        alarm (e.g. 0x85 communication timeout), instead of the bare exception."""
        try:
            yield
        except ModbusExceptionError as exc:
            if exc.code != 4:
                raise
            try:
                state = self._read_state()
            except DriverError:
                raise exc from None
            if state.alarm_code:
                raise DriveAlarm(self.name, state.alarm_code, state.alarm_text) from exc
            raise

    def _stop(self) -> None:
        self._stops += 1  # before sending: a move still waiting for the link is not sent
        self._pulse(INPUT_STOP, urgent=True)

    def _reset_alarm(self) -> None:
        self._pulse(INPUT_ALM_RST)

    def _read_state(self) -> DriveState:
        v = self.read_roles(STATUS_ROLES)
        out = v["output_status"]
        code = v["present_alarm"]
        if not code and out & OUTPUT_ALM_A:
            code = 0xFF
        return DriveState(
            enabled=not (v["input_command"] & INPUT_FREE) and not code,
            homed=bool(out & OUTPUT_HOME_END),
            moving=bool(out & OUTPUT_MOVE),
            in_position=bool(out & OUTPUT_IN_POS),
            alarm_code=code,
            alarm_text=alarm_text(code) if code else "",
            position_counts=v["feedback_position"],
        )

    def _read_position_counts(self) -> int:
        return self.read_roles(("feedback_position",))["feedback_position"]
