"""Machine clocks for the simulator: a scaled real-time clock and a manual clock for tests.

Machine time is in seconds. With ``time_scale`` K the machine runs K times faster than the
wall clock: a 1 s move takes 1/K s of real time, and every timeout the sim applies is scaled too.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """Anything that tells machine time (s) and can wait for an amount of it."""

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    @property
    def time_scale(self) -> float: ...


class ScaledClock:
    """Real time times ``time_scale``, starting at 0 when created."""

    def __init__(self, time_scale: float = 1.0) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self._scale = float(time_scale)
        self._t0 = time.monotonic()

    @property
    def time_scale(self) -> float:
        return self._scale

    def now(self) -> float:
        """Machine seconds since the clock was created."""
        return (time.monotonic() - self._t0) * self._scale

    def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of machine time (``seconds / time_scale`` of real time)."""
        if seconds > 0:
            time.sleep(seconds / self._scale)

class ManualClock:
    """A clock that moves only when told: for unit tests. ``sleep`` advances it."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._lock = threading.Lock()

    @property
    def time_scale(self) -> float:
        return 1.0

    def now(self) -> float:
        with self._lock:
            return self._now

    def advance(self, seconds: float) -> None:
        """Move time forward by ``seconds`` (>= 0)."""
        if seconds < 0:
            raise ValueError("a clock cannot go backwards")
        with self._lock:
            self._now += seconds

    def sleep(self, seconds: float) -> None:
        self.advance(max(seconds, 0.0))

