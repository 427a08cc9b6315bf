"""Thermal drift compensation: periodic drift checks that update the calibration live.

As a machine warms up, the top camera moves against the nozzle (tens of um in the first hour)
and the up-looking camera moves too. :class:`DriftMonitor` says when a check is due: every
``every_units`` units, every ``every_s`` machine seconds, and when the IO board's temperature
(``TEMP_C``) has moved ``temperature_k`` since the last check (each 0 = that trigger off).

A check (:func:`measure_drift`) takes a few seconds between two units, with Z at travel height
and no die on the nozzle:

1. the top camera over the reticle (a fixed cross on the up-looking camera's window, at the
   position the calibration measured): where it is seen minus where it is, is the top camera's
   drift against the axes (the camera-to-nozzle offset);
2. the nozzle tip over the up-looking camera at theta 0: where the tip is (from the axes and
   the run-out) minus where the camera sees it, is that camera's drift.

:class:`DriftCorrectedCalibration` wraps the station calibration and applies both shifts to
every conversion the cycle and the mapping use (top pixel <-> machine, head for the camera,
bottom pixel -> machine), so the model is updated live; each check is journaled
(``drift_update``) by the job runner. A total drift beyond ``limit_mm`` since calibration is
not followed: the runner holds with "recalibrate". Units mm; ``clock`` wall seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

MarkFinder = Callable[[np.ndarray], tuple[float, float] | None]


class DriftCheckError(RuntimeError):
    """A drift check could not measure (a mark not found, no reticle in the calibration)."""


class DriftCorrectedCalibration:
    """The station calibration with live drift shifts (mm): ``top_mm`` is added to every
    top-camera point (and taken off the head for the camera), ``bottom_mm`` to every
    up-looking camera point. Anything else is the wrapped calibration's."""

    def __init__(self, base: Any) -> None:
        self.base = base
        self.top_mm: tuple[float, float] = (0.0, 0.0)
        self.bottom_mm: tuple[float, float] = (0.0, 0.0)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def snapshot(self) -> DriftCorrectedCalibration:
        """A copy with today's shifts that later drift updates leave alone (for a frame
        analysed after a drift check may have run)."""
        copy = DriftCorrectedCalibration(self.base)
        copy.top_mm, copy.bottom_mm = self.top_mm, self.bottom_mm
        return copy

    @property
    def camera_offset(self) -> tuple[float, float]:
        ox, oy = self.base.camera_offset
        return (ox + self.top_mm[0], oy + self.top_mm[1])

    def top_point(self, u: float, v: float, head_x: float, head_y: float) -> tuple[float, float]:
        x, y = self.base.top_point(u, v, head_x, head_y)
        return (x + self.top_mm[0], y + self.top_mm[1])

    def top_pixel(self, x: float, y: float, head_x: float, head_y: float) -> tuple[float, float]:
        return self.base.top_pixel(x - self.top_mm[0], y - self.top_mm[1],
                                   head_x, head_y)

    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]:
        return self.base.head_for_camera_at(x - self.top_mm[0],
                                            y - self.top_mm[1])

    def bottom_point(self, u: float, v: float) -> tuple[float, float]:
        x, y = self.base.bottom_point(u, v)
        return (x + self.bottom_mm[0], y + self.bottom_mm[1])

    def bottom_pixel(self, x: float, y: float) -> tuple[float, float]:
        return self.base.bottom_pixel(x - self.bottom_mm[0],
                                      y - self.bottom_mm[1])

    @property
    def total_mm(self) -> float:
        """The larger of the two shifts' lengths (mm)."""
        return max(math.hypot(*self.top_mm), math.hypot(*self.bottom_mm))


@dataclass
class DriftMonitor:
    """When the next drift check is due (see the module doc); ``clock`` wall s, ``time_scale``
    machine s per wall s."""

    every_units: int = 25
    every_s: float = 300.0
    temperature_k: float = 0.5
    clock: Callable[[], float] = lambda: 0.0
    time_scale: float = 1.0
    units_at_check: int = 0
    time_at_check: float | None = None
    temperature_at_check: float | None = None
    checks: int = 0

    def due(self, units_done: int, temperature_c: float | None) -> str | None:
        """Why a check is due now, or None."""
        if self.time_at_check is None:
            return "first check"
        if self.every_units and units_done - self.units_at_check >= self.every_units:
            return f"{units_done - self.units_at_check} units since the last check"
        machine = (self.clock() - self.time_at_check) * self.time_scale
        if self.every_s and machine >= self.every_s:
            return f"{machine:.0f} s since the last check"
        if (self.temperature_k and temperature_c is not None
                and self.temperature_at_check is not None
                and abs(temperature_c - self.temperature_at_check) >= self.temperature_k):
            change = temperature_c - self.temperature_at_check
            return f"temperature {temperature_c:.2f} C, {change:+.2f} K since the last check"
        return None

    def checked(self, units_done: int, temperature_c: float | None) -> None:
        """A check was made now."""
        self.units_at_check = units_done
        self.time_at_check = self.clock()
        if temperature_c is not None:
            self.temperature_at_check = temperature_c
        self.checks += 1


@dataclass(frozen=True)
class DriftMeasurement:
    """Drift shifts measured now (mm): ``top`` the top camera's, ``bottom`` the up-looking
    camera's; the reticle and tip pixels seen."""

    top: tuple[float, float]
    bottom: tuple[float, float] | None
    reticle_px: tuple[float, float]
    tip_px: tuple[float, float] | None


def measure_drift(motion: Any, top: Any, bottom: Any | None, cal: DriftCorrectedCalibration,
                  bottom_centre_px: tuple[float, float] | None, cross_finder: MarkFinder,
                  tip_finder: MarkFinder | None, move_timeout: float, grab_timeout: float
                  ) -> DriftMeasurement:
    """One drift check (module doc); Z must be at travel height with no die on the nozzle.
    DriftCheckError when a mark is not found."""
    base = cal.base
    reticle = getattr(base, "reticle", None)
    if reticle is None:
        raise DriftCheckError("drift check: the calibration has no reticle position")
    hx, hy = cal.head_for_camera_at(*reticle)
    motion.move({"x": hx, "y": hy}, "drift_check", move_timeout, still=True)
    image = np.asarray(top.grab(timeout=grab_timeout).image)
    found = cross_finder(image)
    if found is None:
        raise DriftCheckError("drift check: the reticle was not found by the top camera")
    hx, hy = motion.position("x"), motion.position("y")
    mx, my = base.top_point(found[0], found[1], hx, hy)
    top_shift = (reticle[0] - mx, reticle[1] - my)
    if bottom is None or bottom_centre_px is None or tip_finder is None:
        return DriftMeasurement(top_shift, None, (found[0], found[1]), None)
    bx, by = cal.bottom_point(*bottom_centre_px)
    hx, hy = cal.head_for_tip_at(bx, by, 0.0)
    motion.move({"x": hx, "y": hy, "theta": 0.0}, "drift_check", move_timeout, still=True)
    image = np.asarray(bottom.grab(timeout=grab_timeout).image)
    tip = tip_finder(image)
    if tip is None:
        raise DriftCheckError("drift check: the nozzle tip was not found by the up-looking "
                              "camera")
    tx, ty = cal.tip_position(motion.position("x"), motion.position("y"),
                              motion.position("theta"))
    sx, sy = base.bottom_point(tip[0], tip[1])
    return DriftMeasurement(top_shift, (tx - sx, ty - sy), (found[0], found[1]),
                            (tip[0], tip[1]))
