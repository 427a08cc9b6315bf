"""Backlash (lost motion) of one axis: the load lags the motor by up to half the play.

The encoder sits on the motor, so the drive never sees it. The load position ``L`` follows
the motor position ``m`` through a dead band of width ``play``:
``L = clamp(L_before, m - play / 2, m + play / 2)``; after a move in +direction the load sits
``play / 2`` behind the motor, after a move in -direction ``play / 2`` ahead. The planned
profile's constant-jerk pieces are each monotonic, so the clamp applied piece by piece is exact.
"""

from __future__ import annotations

import bisect
from typing import Any


class Backlash:
    """Load position of one axis through its ``play`` (units), starting with load = motor at
    ``start``. :meth:`replan` runs under the axis's lock; :meth:`load` may run on any thread
    (it reads one consistent plan)."""

    def __init__(self, play: float, start: float) -> None:
        if not play >= 0.0:
            raise ValueError(f"backlash play must be >= 0, got {play}")
        self.play = play
        self.half = play / 2.0
        # (piece start times, load at the start of each piece), replaced as one object so a
        # reader on another thread never sees the two lists of different plans
        self._table: tuple[list[float], list[float]] = ([float("-inf")], [start])

    def load(self, t: float, motor: float) -> float:
        """Load position for motor position ``motor`` at machine time ``t``."""
        if self.half == 0.0:
            return motor
        times, loads = self._table
        i = bisect.bisect_right(times, t) - 1
        return min(max(loads[i], motor - self.half), motor + self.half)

    def replan(self, t: float, motor_now: float, segments: list[Any]) -> None:
        """The motor follows ``segments`` (``sim.motion.Segment``) from ``t`` on, starting at
        ``motor_now``."""
        if self.half == 0.0:
            return
        current = self.load(t, motor_now)
        times, loads = [float("-inf")], [current]
        for seg in segments:
            if seg.t0 + seg.duration <= t:
                continue
            end = seg.position(seg.duration)
            times.append(max(seg.t0, t))
            loads.append(current)
            current = min(max(current, end - self.half), end + self.half)
        if segments:
            last = segments[-1]
            times.append(max(last.t0 + last.duration, t))
            loads.append(current)
        self._table = (times, loads)

    def to_dict(self) -> dict[str, Any]:
        return {"play": self.play,
                "model": "load = clamp(load_before, motor - play/2, motor + play/2); the "
                         "drive's encoder reads the motor"}
