"""Interlocks that act on their own: e-stop -> Abort; door open, vacuum supply low -> Hold.

:class:`Interlocks` reads the safety inputs through a function (typically ``station.io.status``,
whose :class:`drivers.ioboard.IoStatus` has ``estop``, ``door_open`` and ``supply_kpa``), keeps a
debounced set of active :class:`Condition` s, and commands the :class:`StateMachine`:

- ``estop`` (pressed): Abort at once (no debounce), from every state that accepts Abort.
- ``door_open``, ``supply_low`` (supply below ``supply_min_kpa``) and ``io_lost`` (the safety
  inputs could not be read ``max_read_failures`` times in a row): Hold where the state and the
  mode allow it; in every other acting state (Resetting, Starting, Completing, Unholding; and
  Execute in Manual mode, which has no Hold) Stop instead, so every mode keeps these
  interlocks. A condition must persist ``debounce_s`` (clock time) to act, and be gone as long
  to clear.
- The commands go through the state machine, whose stop listener
  (:mod:`controller.station.motion_stop`) quick-stops the drives in the same call.
- While a condition is active, a guard on the state machine refuses the commands that would
  move the machine again: Reset, Start, Unhold, Unsuspend (and Clear while the e-stop is
  pressed; Reset is allowed with a low supply). Stop, Abort and Hold are never refused.

The operator clears: close the door -> ``Unhold``; release the e-stop -> ``Clear``, ``Reset``.

Call :meth:`Interlocks.poll` periodically (the operation loop does, or :meth:`start` runs a
poller thread). Each act is reported as a :class:`Trip` to ``on_trip`` (e.g. to journal a fault
of class ``interlock``) and returned by :meth:`poll`. Tests inject ``clock`` and ``read``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from controller.station.states import ACTING_STATES, Command, CommandRefused, State, StateMachine

__all__ = ["Condition", "Interlocks", "SafetyInputs", "SafetyReading", "Trip"]

log = logging.getLogger(__name__)


class SafetyReading(Protocol):
    """What the interlocks read: ``drivers.ioboard.IoStatus`` fits."""

    @property
    def estop(self) -> bool: ...

    @property
    def door_open(self) -> bool: ...

    @property
    def supply_kpa(self) -> float: ...


@dataclass(frozen=True)
class SafetyInputs:
    """A plain :class:`SafetyReading` (for tests and adapters)."""

    estop: bool = False
    door_open: bool = False
    supply_kpa: float = 80.0


class Condition(StrEnum):
    """An interlock condition."""

    ESTOP = "estop"
    DOOR_OPEN = "door_open"
    SUPPLY_LOW = "supply_low"
    IO_LOST = "io_lost"


_HOLDING = (Condition.DOOR_OPEN, Condition.SUPPLY_LOW, Condition.IO_LOST)
#: acting states in which a holding condition stops the machine when Hold is not possible
_STOP_INSTEAD = ACTING_STATES - {State.HOLDING, State.STOPPING, State.ABORTING, State.CLEARING}
_MOVING = frozenset({Command.RESET, Command.START, Command.UNHOLD, Command.UNSUSPEND})
#: while the inputs stay unreadable, one warning per this many failed reads
LOG_EVERY = 100


@dataclass(frozen=True)
class Trip:
    """One act of the interlocks: ``condition`` made ``command`` in ``state`` at ``time``."""

    condition: Condition
    command: Command
    state: State
    time: float
    message: str


class Interlocks:
    """Debounced safety conditions acting on ``machine``; see the module doc.

    ``read()`` returns a :class:`SafetyReading` or raises (counted towards ``io_lost``).
    Thresholds: ``supply_min_kpa`` (kPa), ``debounce_s`` (s of ``clock``).
    """

    def __init__(
        self,
        machine: StateMachine,
        read: Callable[[], SafetyReading],
        *,
        supply_min_kpa: float = 60.0,
        debounce_s: float = 0.02,
        max_read_failures: int = 3,
        clock: Callable[[], float] = time.monotonic,
        on_trip: Callable[[Trip], None] | None = None,
    ) -> None:
        if debounce_s < 0:
            raise ValueError(f"debounce_s: must be >= 0, got {debounce_s}")
        if max_read_failures < 1:
            raise ValueError(f"max_read_failures: must be >= 1, got {max_read_failures}")
        self._machine = machine
        self._read = read
        self._supply_min = float(supply_min_kpa)
        self._debounce = float(debounce_s)
        self._max_failures = max_read_failures
        self._clock = clock
        self._on_trip = on_trip
        self._lock = threading.RLock()
        self._active: set[Condition] = set()
        self._raw_since: dict[Condition, float] = {}  # when the raw value last changed
        self._raw: dict[Condition, bool] = {c: False for c in Condition}
        self._failures = 0
        self._last_error = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._remove_guard = machine.add_guard(self._guard)

    @property
    def active(self) -> frozenset[Condition]:
        """Conditions active now (debounced)."""
        with self._lock:
            return frozenset(self._active)

    def describe(self) -> list[str]:
        """Human text of each active condition (for the API and the progress line)."""
        with self._lock:
            return [self._text(c) for c in sorted(self._active)]

    def poll(self) -> list[Trip]:
        """Read the inputs once, update the conditions, act; return what was done."""
        now = self._clock()
        try:
            reading = self._read()
        except Exception as exc:  # any reader failure counts; the loop must go on
            with self._lock:
                self._failures += 1
                failures = self._failures
                self._last_error = f"{type(exc).__name__}: {exc}"
                lost = failures >= self._max_failures
            # the first failure, the one that makes io_lost, then one line per LOG_EVERY
            # (a poller at 10-50 ms would otherwise write 20-100 lines a second)
            loud = failures in (1, self._max_failures) or failures % LOG_EVERY == 0
            log.log(logging.WARNING if loud else logging.DEBUG,
                    "interlock inputs unreadable (%d in a row): %s", failures, exc)
            with self._lock:
                self._update(Condition.IO_LOST, lost, now)
        else:
            with self._lock:
                failures, self._failures = self._failures, 0
            if failures:
                log.info("interlock inputs readable again after %d failed reads", failures)
            raw = {
                Condition.ESTOP: bool(reading.estop),
                Condition.DOOR_OPEN: bool(reading.door_open),
                Condition.SUPPLY_LOW: float(reading.supply_kpa) < self._supply_min,
                Condition.IO_LOST: False,
            }
            with self._lock:
                for cond, value in raw.items():
                    self._update(cond, value, now)
        return self._act(now)

    # ---- internals -----------------------------------------------------------------------

    def _update(self, cond: Condition, value: bool, now: float) -> None:
        if value != self._raw[cond]:
            self._raw[cond] = value
            self._raw_since[cond] = now
        since = self._raw_since.get(cond, now)
        delay = 0.0 if cond is Condition.ESTOP and value else self._debounce
        if (cond in self._active) != value and now - since >= delay:
            if value:
                self._active.add(cond)
                log.warning("interlock: %s", self._text(cond))
            else:
                self._active.discard(cond)
                log.info("interlock cleared: %s", cond.value)

    def _text(self, cond: Condition) -> str:
        if cond is Condition.ESTOP:
            return "e-stop pressed"
        if cond is Condition.DOOR_OPEN:
            return "door open"
        if cond is Condition.SUPPLY_LOW:
            return f"vacuum supply below {self._supply_min:g} kPa"
        return f"safety inputs unreadable ({self._last_error})"

    def _act(self, now: float) -> list[Trip]:
        trips: list[Trip] = []
        active = self.active
        if Condition.ESTOP in active:
            trip = self._try(Condition.ESTOP, Command.ABORT, now)
            if trip:
                trips.append(trip)
        for cond in _HOLDING:
            if cond not in active:
                continue
            trip = self._try(cond, Command.HOLD, now)
            if trip is None and self._machine.state in _STOP_INSTEAD:
                trip = self._try(cond, Command.STOP, now)
            if trip:
                trips.append(trip)
        for trip in trips:
            if self._on_trip is not None:
                try:
                    self._on_trip(trip)
                except Exception:
                    log.exception("interlock on_trip callback failed for %s", trip)
        return trips

    def _try(self, cond: Condition, cmd: Command, now: float) -> Trip | None:
        state = self._machine.state
        if not self._machine.can(cmd):
            return None
        message = f"interlock: {self._text(cond)} -> {cmd.value}"
        try:
            self._machine.command(cmd, reason=message)
        except CommandRefused:  # the state moved under us; next poll tries again
            return None
        return Trip(cond, cmd, state, now, message)

    def _guard(self, state: State, cmd: Command) -> str | None:
        with self._lock:
            active = set(self._active)
        if Condition.ESTOP in active and (cmd in _MOVING or cmd is Command.CLEAR):
            return "interlock: e-stop pressed"
        for cond in (Condition.DOOR_OPEN, Condition.IO_LOST, Condition.SUPPLY_LOW):
            if cond not in active or cmd not in _MOVING:
                continue
            if cond is Condition.SUPPLY_LOW and cmd is Command.RESET:
                continue
            return f"interlock: {self._text(cond)}"
        return None

    # ---- poller thread -------------------------------------------------------------------

    def start(self, period_s: float = 0.05) -> None:
        """Poll every ``period_s`` real seconds in a daemon thread until :meth:`close`."""
        if period_s <= 0:
            raise ValueError(f"period_s: must be > 0, got {period_s}")
        with self._lock:
            if self._thread is not None:
                return
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, args=(period_s,), name="chipcell-interlocks", daemon=True
            )
            self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            try:
                self.poll()
            except Exception:
                log.exception("interlock poll failed")

    def close(self, timeout: float = 2.0) -> None:
        """Stop the poller (if any) and remove the guard; idempotent."""
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            self._thread = None
        self._remove_guard()
