"""The one motion-axis interface every backend implements, plus group moves.

Public methods live in :class:`Axis`; a backend (Modbus, CANopen, a test double) fills the
private hooks, which work in drive counts. The base class converts units (mm or deg) to counts
with the configured ``scale`` (counts per unit) and runs the waiting loops with an injected
clock, so every wait has a timeout and unit tests need no real sleeps. Every wait also takes an
optional ``cancel`` event (``threading.Event``), checked on every poll: once it is set the wait
raises :class:`MotionCancelled` (the axis is not stopped by that; whoever set the event stops
the drives). :meth:`Axis.stop` and :meth:`Axis.quick_stop` may be called from another thread
while one thread waits on the same axis; a backend sends them without waiting for that
thread's poll loop (at most for the one request in flight).
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Protocol

from drivers.errors import DriveAlarm, MotionCancelled, MotionTimeout

UNITS = ("mm", "deg")


@dataclass(frozen=True)
class AxisStatus:
    """What a drive reports, in axis units (``position`` in mm or deg)."""

    enabled: bool
    homed: bool
    moving: bool
    in_position: bool
    alarm_code: int
    alarm_text: str
    position: float


@dataclass(frozen=True)
class DriveState:
    """What a backend hook reports, in drive counts."""

    enabled: bool
    homed: bool
    moving: bool
    in_position: bool
    alarm_code: int
    alarm_text: str
    position_counts: int


class Axis(ABC):
    """A motion axis. ``name`` (e.g. "x"), ``unit`` ("mm" | "deg"), ``scale`` counts per unit.

    ``default_velocity`` (unit/s) and ``default_accel`` (unit/s^2) apply when a move gives none.
    ``tolerance`` (unit) is how close to the target the position must be for a move to be done.
    """

    def __init__(
        self,
        name: str,
        unit: str,
        scale: float,
        *,
        default_velocity: float,
        default_accel: float,
        tolerance: float = 0.001,
        poll_interval: float = 0.002,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if unit not in UNITS:
            raise ValueError(f"axis {name}: unit must be one of {UNITS}, got {unit!r}")
        if not scale > 0:
            raise ValueError(f"axis {name}: scale must be > 0 counts/{unit}, got {scale}")
        if not (default_velocity > 0 and default_accel > 0):
            raise ValueError(f"axis {name}: default velocity and acceleration must be > 0")
        self.name = name
        self.unit = unit
        self.scale = float(scale)
        self.default_velocity = float(default_velocity)
        self.default_accel = float(default_accel)
        self.tolerance = float(tolerance)
        self.poll_interval = float(poll_interval)
        self._clock = clock
        self._sleep = sleep
        self._target_counts: int | None = None
        self._stop_count = 0  # stop() / quick_stop() calls, from any thread
        self.home_settle = 0.1  # s: how long "homed, at rest" must hold if no start was seen

    # --- unit conversion ------------------------------------------------------------------
    def to_counts(self, value: float) -> int:
        """Axis units -> drive counts (rounded)."""
        return round(value * self.scale)

    def from_counts(self, counts: int) -> float:
        """Drive counts -> axis units."""
        return counts / self.scale

    # --- public interface -----------------------------------------------------------------
    def enable(self) -> None:
        """Energise the drive (idempotent)."""
        self._enable()

    def disable(self) -> None:
        """De-energise the drive (idempotent)."""
        self._disable()

    def home(self, timeout: float = 30.0, cancel: threading.Event | None = None) -> None:
        """Run the drive's homing and wait until it reports homed (MotionTimeout after
        ``timeout`` s, DriveAlarm, MotionCancelled once ``cancel`` is set or another thread
        stopped the axis)."""
        self._target_counts = None
        stops = self._stop_count  # a stop from another thread from here on ends the wait
        self._start_homing()
        started = self._clock()
        deadline = started + timeout
        seen_start = False  # a drive may report the old HOME-END for a moment
        while True:
            self._check_cancel(cancel, "homing")
            state = self._read_state()
            self._check_stopped(stops, "homing")
            self._raise_if_alarm(state)
            seen_start = seen_start or state.moving or not state.homed
            settled = seen_start or self._clock() - started >= self.home_settle
            if state.homed and not state.moving and settled:
                break
            if self._clock() > deadline:
                raise MotionTimeout(f"axis {self.name}: homing did not finish within {timeout} s",
                                    self.name)
            self._sleep(self.poll_interval)
        self._finish_homing()

    def check_move(  # noqa: B027
        self, position: float, velocity: float | None = None, accel: float | None = None
    ) -> None:
        """Raise if a move to ``position`` would be refused; sends nothing. Base: no checks."""

    def move_to(self, position: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        """Start an absolute move (unit, unit/s, unit/s^2); returns once the drive accepted it."""
        self.check_move(position, velocity, accel)
        v = self.default_velocity if velocity is None else velocity
        a = self.default_accel if accel is None else accel
        if not (v > 0 and a > 0):
            raise ValueError(f"axis {self.name}: velocity and acceleration must be > 0, "
                             f"got {v}, {a}")
        counts = self.to_counts(position)
        self._start_move(counts, max(1, round(v * self.scale)), max(1, round(a * self.scale)))
        self._target_counts = counts

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None) -> None:
        """Wait until the last move is done: at rest, in position and within ``tolerance`` of
        its target (after a stop, or with no move yet: at rest). MotionTimeout after
        ``timeout`` s, DriveAlarm as soon as the drive reports one, MotionCancelled at the
        next poll once ``cancel`` is set (the axis keeps moving: the canceller stops it), or
        once another thread stopped the move being waited for (it never got there)."""
        deadline = self._clock() + timeout
        tolerance_counts = self.tolerance * self.scale
        stops = self._stop_count
        waited_for = self._target_counts
        while True:
            self._check_cancel(cancel, "wait in position")
            state = self._read_state()
            self._raise_if_alarm(state)
            self._check_cancel(cancel, "wait in position")  # set while the read was out
            if waited_for is not None:
                self._check_stopped(stops, f"the move to {self.from_counts(waited_for):g} "
                                           f"{self.unit}")
            if self._target_counts is None:
                done = not state.moving
            else:
                done = (state.in_position and not state.moving
                        and abs(state.position_counts - self._target_counts) <= tolerance_counts)
            if done:
                return
            if self._clock() > deadline:
                raise MotionTimeout(
                    f"axis {self.name}: not in position within {timeout} s (at "
                    f"{self.from_counts(state.position_counts):g} {self.unit}, moving="
                    f"{state.moving})", self.name)
            self._sleep(self.poll_interval)

    def stop(self) -> None:
        """Decelerate to a stop with the configured deceleration. Callable from any thread,
        also while another thread waits on this axis."""
        self._target_counts = None
        self._stop_count += 1
        self._stop()

    def quick_stop(self) -> None:
        """Stop as fast as the drive can. Callable from any thread, also while another thread
        waits on this axis. The drive stays energised, holding where it stopped; the next
        move starts from there."""
        self._target_counts = None
        self._stop_count += 1
        self._quick_stop()

    def reset_alarm(self) -> None:
        """Clear a drive alarm / fault (the cause must be gone)."""
        self._reset_alarm()

    def close(self) -> None:
        """Release this axis' resources (a shared link is closed by its owner)."""
        self._close()

    @property
    def position(self) -> float:
        """Present (feedback) position in axis units."""
        return self.from_counts(self._read_position_counts())

    def sample_position(self) -> float:
        """A fresh feedback position (axis units) read when called, for sampling a motion
        (a ring-down): the drive is asked, never a cached reading. Base: :attr:`position`."""
        return self.position

    @property
    def status(self) -> AxisStatus:
        """Present drive status in axis units."""
        s = self._read_state()
        return AxisStatus(s.enabled, s.homed, s.moving, s.in_position, s.alarm_code,
                          s.alarm_text, self.from_counts(s.position_counts))

    @property
    def target(self) -> float | None:
        """Target of the last accepted move (unit), None after homing/stop or before any move."""
        return None if self._target_counts is None else self.from_counts(self._target_counts)

    def _check_stopped(self, stops: int, what: str) -> None:
        if self._stop_count != stops:
            raise MotionCancelled(self.name, f"axis {self.name}: {what} was stopped while "
                                             "waiting for it")

    def _check_cancel(self, cancel: threading.Event | None, what: str) -> None:
        if cancel is not None and cancel.is_set():
            raise MotionCancelled(self.name, f"axis {self.name}: {what} cancelled")

    def _raise_if_alarm(self, state: DriveState) -> None:
        if state.alarm_code:
            raise DriveAlarm(self.name, state.alarm_code, state.alarm_text)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} ({self.unit})>"

    # --- backend hooks (counts) -------------------------------------------------------------
    @abstractmethod
    def _enable(self) -> None: ...

    @abstractmethod
    def _disable(self) -> None: ...

    @abstractmethod
    def _start_homing(self) -> None: ...

    def _finish_homing(self) -> None:  # noqa: B027
        """Called once the drive reports homed (e.g. to switch back to position mode)."""

    @abstractmethod
    def _start_move(self, target: int, velocity: int, accel: int) -> None: ...

    @abstractmethod
    def _stop(self) -> None: ...

    def _quick_stop(self) -> None:
        self._stop()

    @abstractmethod
    def _reset_alarm(self) -> None: ...

    @abstractmethod
    def _read_state(self) -> DriveState: ...

    def _read_position_counts(self) -> int:
        return self._read_state().position_counts

    def _close(self) -> None:  # noqa: B027
        """Nothing to release by default."""


class GroupChecker(Protocol):
    """Something that checks several axis moves jointly (see drivers.safety.MotionGuard)."""

    def check_group(self, targets: Mapping[str, float]) -> None: ...


def move_together(targets: Mapping[Axis, float], velocity: float | None = None,
                  rates: Mapping[Axis, tuple[float, float]] | None = None) -> None:
    """Start every move in ``targets`` ({axis: position}); all are checked before any is sent.

    Guarded axes sharing a guard are also checked as a group (e.g. Z down with X moving).
    ``velocity`` (unit/s) applies to every axis, clamped per axis by its guard; ``rates``
    ({axis: (velocity unit/s, accel unit/s^2)}) gives an axis its own instead.
    """
    rates = rates or {}
    guards: dict[int, tuple[GroupChecker, dict[str, float]]] = {}
    for axis, position in targets.items():
        guard = getattr(axis, "guard", None)
        if guard is not None:
            guards.setdefault(id(guard), (guard, {}))[1][axis.name] = position
    for guard, group in guards.values():
        guard.check_group(group)
    for axis, position in targets.items():
        axis.check_move(position, *rates.get(axis, (velocity,)))
    for axis, position in targets.items():
        axis.move_to(position, *rates.get(axis, (velocity,)))


def wait_all(axes: Iterable[Axis], timeout: float, clock: Callable[[], float] = time.monotonic,
             cancel: threading.Event | None = None) -> None:
    """Wait until every axis is in position, ``timeout`` s in all (MotionTimeout, DriveAlarm,
    MotionCancelled at the next poll once ``cancel`` is set)."""
    deadline = clock() + timeout
    for axis in axes:
        axis.wait_in_position(max(0.0, deadline - clock()), cancel)
