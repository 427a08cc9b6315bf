"""Communication watchdog of a simulated drive, counted in WALL time.

A drive's master (the controller) produces heartbeats or Modbus requests on its own real
clock whatever the sim's ``--time-scale``, so the watchdog compares wall seconds (default
``time.monotonic``; unit tests inject a fake): at time scale 10 a 100 ms watchdog still
trips after 100 ms of real silence, i.e. 1 s of machine time.

Life cycle: off while the time is 0. :meth:`CommWatchdog.set_time` changes the time and
waits for the next :meth:`kick` before monitoring (CiA 301: monitoring starts at the first
heartbeat). Every kick restarts the timer. :meth:`expired` reports a trip once; monitoring
then waits for the next kick again (no repeated trips while the master stays silent).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

WallClock = Callable[[], float]


class CommWatchdog:
    """One watched master. Thread-safe. ``wall`` gives wall seconds."""

    def __init__(self, wall: WallClock = time.monotonic) -> None:
        self._wall = wall
        self._lock = threading.Lock()
        self._time = 0.0
        self._last: float | None = None  # wall time of the last kick while monitoring
        self.kicks_since_trip = 0
        self.tripped = False

    @property
    def time(self) -> float:
        """Watchdog time in wall seconds (0 = off)."""
        return self._time

    @property
    def monitoring(self) -> bool:
        """True while the timer runs (time set and kicked since the last set or trip)."""
        return self._last is not None

    def set_time(self, seconds: float) -> None:
        """Set the time (wall s, >= 0; 0 switches monitoring off). Raises ValueError if < 0.

        Monitoring starts at the next :meth:`kick`; an earlier trip is forgotten.
        """
        if not seconds >= 0:
            raise ValueError(f"watchdog time must be >= 0 s, got {seconds}")
        with self._lock:
            self._time = float(seconds)
            self._last = None
            self.tripped = False

    def kick(self) -> None:
        """The master was heard now: (re)start the timer if a time is set."""
        with self._lock:
            if self._time > 0:
                self._last = self._wall()
            self.kicks_since_trip += 1

    def expired(self) -> bool:
        """True once when the master has been silent for longer than the time."""
        with self._lock:
            if self._last is None or self._wall() - self._last <= self._time:
                return False
            self._last = None
            self.tripped = True
            self.kicks_since_trip = 0
            return True

    def heard_since_trip(self) -> bool:
        """True if the master was heard after the last trip (or none happened)."""
        with self._lock:
            return not self.tripped or self.kicks_since_trip > 0
