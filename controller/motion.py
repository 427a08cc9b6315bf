"""Coordinated moves for the cycle, with a ledger of the motion-limited time they allow.

The cycle moves axes by name ("x", "y", "z", "theta"); this module turns a dict of targets into
one ``drivers.axis.move_together`` call (checked first, nothing sent if any axis refuses) and
waits for all of them with one timeout. For each move it also books the time the trapezoid
profile allows (the slowest axis of the move, machine seconds) so that the report can compare
the actual cycle time with the motion-limited one (issue 7).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol


class AxisLike(Protocol):
    """The part of ``drivers.axis.Axis`` the cycle uses (positions in mm or deg)."""

    name: str

    def move_to(
        self, position: float, velocity: float | None = None, accel: float | None = None
    ) -> None: ...

    def wait_in_position(self, timeout: float) -> None: ...

    @property
    def position(self) -> float: ...


@dataclass(frozen=True)
class AxisProfile:
    """Trapezoid limits of one axis: ``velocity`` (mm/s or deg/s), ``accel`` (per s^2)."""

    velocity: float
    accel: float

    def move_time(self, distance: float) -> float:
        """Machine seconds a trapezoid (or triangle) profile needs for ``distance``."""
        d = abs(distance)
        if d == 0.0:
            return 0.0
        v, a = self.velocity, self.accel
        if d >= v * v / a:
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)


#: machine.md defaults: x, y 400 mm/s, 4000 mm/s^2; z 100 mm/s, 2000; theta 720 deg/s, 7200.
DEFAULT_PROFILES: dict[str, AxisProfile] = {
    "x": AxisProfile(400.0, 4000.0),
    "y": AxisProfile(400.0, 4000.0),
    "z": AxisProfile(100.0, 2000.0),
    "theta": AxisProfile(720.0, 7200.0),
}


@dataclass
class MotionLedger:
    """Profile-limited time of the moves made, per label (machine s)."""

    seconds: dict[str, float] = field(default_factory=dict)

    def book(self, label: str, seconds: float) -> None:
        self.seconds[label] = self.seconds.get(label, 0.0) + seconds

    def take(self) -> dict[str, float]:
        """Return the booked times and start a new ledger."""
        out, self.seconds = self.seconds, {}
        return out


def _default_move_together(targets: Mapping[Any, float]) -> None:
    from drivers.axis import move_together

    move_together(targets)


def _default_wait_all(axes: Iterable[Any], timeout: float) -> None:
    from drivers.axis import wait_all

    wait_all(list(axes), timeout)


class Motion:
    """Start and finish coordinated moves of named axes.

    ``move_together`` and ``wait_all`` default to the drivers' functions; tests may pass
    their own. ``profiles`` give the motion-limited time booked in :attr:`ledger`.
    """

    def __init__(
        self,
        axes: Mapping[str, AxisLike],
        profiles: Mapping[str, AxisProfile] | None = None,
        move_together: Callable[[Mapping[Any, float]], None] | None = None,
        wait_all: Callable[[Iterable[Any], float], None] | None = None,
    ) -> None:
        self.axes = dict(axes)
        self.profiles = dict(profiles or DEFAULT_PROFILES)
        self._move_together = move_together or _default_move_together
        self._wait_all = wait_all or _default_wait_all
        self.ledger = MotionLedger()
        self._moving: list[str] = []

    def position(self, name: str) -> float:
        return self.axes[name].position

    def start(self, targets: Mapping[str, float], label: str) -> None:
        """Start moving every named axis to its target together (returns once accepted)."""
        moves = {n: float(t) for n, t in targets.items()}
        profile_time = 0.0
        for name, target in moves.items():
            profile = self.profiles.get(name)
            if profile is not None:
                profile_time = max(
                    profile_time, profile.move_time(target - self.axes[name].position)
                )
        self._move_together({self.axes[n]: t for n, t in moves.items()})
        self._moving = list(moves)
        self.ledger.book(label, profile_time)

    def wait(self, timeout: float) -> None:
        """Wait until the axes of the last :meth:`start` are in position (``timeout`` s)."""
        names, self._moving = self._moving, []
        if names:
            self._wait_all([self.axes[n] for n in names], timeout)

    def move(self, targets: Mapping[str, float], label: str, timeout: float) -> None:
        """Start a move and wait for it."""
        self.start(targets, label)
        self.wait(timeout)
