"""Motion log of one simulated axis: what it was told and when it came to rest, in MACHINE time.

Events (plain dicts, JSON-able; positions physical, machine frame, mm or deg; t machine s):

- ``{"event": "move", "t", "from", "target", "velocity", "detail"}``: a move started
  (``detail`` "move" or "home"; ``velocity`` the commanded speed, units/s);
- ``{"event": "stop", "t", "kind", "detail", "position", "velocity"}``: the axis began to
  stop while moving; ``kind`` is "stop" | "quick_stop" | "alarm" | "watchdog";
- ``{"event": "rest", "t", "position"}``: the axis came to standstill after a move or a stop
  (the exact machine time the motion profile ends, recorded once that time has passed).

The log keeps the last :data:`MAX_EVENTS` events. It is not thread-safe by itself: the
:class:`sim.motion.Axis` that owns it serialises access.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Literal

MAX_EVENTS = 2000

StopKind = Literal["stop", "quick_stop", "alarm", "watchdog"]
STOP_KINDS: tuple[str, ...] = ("stop", "quick_stop", "alarm", "watchdog")


class MotionLog:
    """Bounded event list plus the rest still to come of the motion in progress."""

    def __init__(self, max_events: int = MAX_EVENTS) -> None:
        if max_events < 1:
            raise ValueError(f"max_events must be >= 1, got {max_events}")
        self._events: deque[dict[str, Any]] = deque(maxlen=max_events)
        self._pending_rest: tuple[float, float] | None = None  # (t, position)

    def move(self, t: float, start: float, target: float, velocity: float,
             detail: str = "move") -> None:
        """A move from ``start`` to ``target`` at ``velocity`` started at ``t``."""
        self._events.append({"event": "move", "t": t, "from": start, "target": target,
                             "velocity": velocity, "detail": detail})

    def stop(self, t: float, kind: StopKind, detail: str, position: float,
             velocity: float) -> None:
        """The axis began to stop at ``t`` (at ``position``, moving at ``velocity``)."""
        if kind not in STOP_KINDS:
            raise ValueError(f"stop kind must be one of {STOP_KINDS}, got {kind!r}")
        self._events.append({"event": "stop", "t": t, "kind": kind, "detail": detail,
                             "position": position, "velocity": velocity})

    def expect_rest(self, t: float, position: float) -> None:
        """The motion now planned ends at ``t`` at ``position`` (replaces an earlier plan)."""
        self._pending_rest = (t, position)

    def cancel_rest(self) -> None:
        """The planned motion was replaced before it ended: no rest is due."""
        self._pending_rest = None

    def flush(self, now: float) -> None:
        """Record the planned rest if its time has come by ``now``."""
        pending = self._pending_rest
        if pending is not None and pending[0] <= now:
            self._pending_rest = None
            self._events.append({"event": "rest", "t": pending[0], "position": pending[1]})

    def events(self, now: float, since: float | None = None) -> list[dict[str, Any]]:
        """Copies of the events up to ``now`` (those at ``t >= since`` if given)."""
        self.flush(now)
        return [dict(e) for e in self._events if since is None or e["t"] >= since]
