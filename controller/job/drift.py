"""Thermal drift compensation: periodic drift checks that update the calibration live.

As a machine warms up, the top camera moves against the nozzle (tens of um in the first hour)
and the up-looking camera moves too. :class:`DriftMonitor` says when a check is due: every
``every_units`` units, every ``every_s`` machine seconds, and when the IO board's temperature
(``TEMP_C``) has moved ``temperature_k`` since the last check (each 0 = that trigger off).

A check (:func:`measure_drift`) takes a few seconds between two units, with Z at travel height
and no die on the nozzle:

1. the top camera over the machine fiducial, then over the reticle (a fixed cross on the
   up-looking camera's window), both at the positions the calibration measured: where each
   is seen minus where it is, is its shift;
2. the nozzle tip over the up-looking camera at theta 0: where the tip is (from the axes and
   the run-out) minus where the camera sees it, is that camera's drift.

The axes expand with the machine (their scale, tens of ppm over a warm-up): a mark at head
reading ``r`` then shifts by ``s * r`` on top of the camera's own drift. The controller works
in the frame of the axes' readings, and what a placement needs in it is the camera's offset
from the nozzle: the reticle's shift less ``s`` times the reticle's x, y (the camera's axis
over it). So the reticle's shift alone, taken as the camera's, would put every die ``s``
times 150 mm off (10 um at 70 ppm) where no check at all leaves ``s`` times the 40 mm camera
offset. ``scale`` (``[compensation] drift_scale``) says what is done about it:

- ``"xy"`` (default): the x scale from the two marks' shifts (130 mm apart in x on the
  standard machine) is taken off, and y is taken to expand as x does (the marks are level in
  y, so y's own scale is not measured: same screws or scales on both axes). The shifts are
  compared with the calibration's ``drift_reference`` (both marks seen the way a check sees
  them, at the end of ``chipcell calibrate``), so a check compares like with like. (The
  calibration's own fiducial and reticle once came from steps minutes apart and disagreed
  with them by 1-2 um on the realistic simulator, 10 ppm of scale; since the fiducial is
  seen right after the reticle, by under 0.1 um);
- ``"x"``: x's only (y's part, ``s`` times the reticle's y, is left);
- ``"off"``: the reticle only, its whole shift taken as the camera's.

:class:`DriftCorrectedCalibration` wraps the station calibration and applies both shifts to
every conversion the cycle and the mapping use (top pixel <-> machine, head for the camera,
bottom pixel -> machine), so the model is updated live; each check is journaled
(``drift_update``) by the job runner. A total drift beyond ``limit_mm`` since calibration is
not followed: the runner holds with "recalibrate". Units mm; ``clock`` wall seconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

MarkFinder = Callable[[np.ndarray], tuple[float, float] | None]

#: what a drift check does about the axes' thermal scale (module doc)
DriftScale = Literal["off", "x", "xy"]
SCALE_MODES: tuple[str, ...] = get_args(DriftScale)
#: the fiducial and the reticle must be this far apart in x (mm) to measure the x scale
MIN_SCALE_SPAN_MM = 50.0


class DriftCheckError(RuntimeError):
    """A drift check could not measure (a mark not found, no reticle in the calibration);
    ``remedy`` says what the operator does about it."""

    def __init__(self, message: str,
                 remedy: str = "recalibrate (chipcell calibrate), then Unhold") -> None:
        super().__init__(message)
        self.remedy = remedy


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
    """Drift measured now (mm): ``top`` the top camera's offset shift to apply, ``bottom`` the
    up-looking camera's; the reticle and tip pixels seen. With the scale measured: ``scale``
    the x, y relative scale change of the axes (dimensionless, y's as configured), and the
    two marks' own shifts (``reticle_shift``, ``fiducial_shift``) and the fiducial's pixel."""

    top: tuple[float, float]
    bottom: tuple[float, float] | None
    reticle_px: tuple[float, float]
    tip_px: tuple[float, float] | None
    scale: tuple[float, float] | None = None
    reticle_shift: tuple[float, float] | None = None
    fiducial_shift: tuple[float, float] | None = None
    fiducial_px: tuple[float, float] | None = None


@dataclass(frozen=True)
class _MarkSeen:
    seen: tuple[float, float]  # where it is seen now (machine mm, the calibration's model)
    shift: tuple[float, float]  # calibrated position - seen, mm
    px: tuple[float, float]
    head: tuple[float, float]  # the x, y readings it was seen at, mm


def _look_at_mark(motion: Any, top: Any, cal: DriftCorrectedCalibration,
                  mark: tuple[float, float], what: str, cross_finder: MarkFinder,
                  move_timeout: float, grab_timeout: float) -> _MarkSeen:
    hx, hy = cal.head_for_camera_at(*mark)
    motion.move({"x": hx, "y": hy}, "drift_check", move_timeout, still=True)
    image = np.asarray(top.grab(timeout=grab_timeout).image)
    found = cross_finder(image)
    if found is None:
        raise DriftCheckError(f"drift check: the {what} was not found by the top camera")
    hx, hy = motion.position("x"), motion.position("y")
    mx, my = cal.base.top_point(found[0], found[1], hx, hy)
    return _MarkSeen((mx, my), (mark[0] - mx, mark[1] - my), (found[0], found[1]), (hx, hy))


def _drift_reference(base: Any) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The calibration's drift reference: the fiducial and the reticle (x, y mm) as step 9 of
    :mod:`controller.calibration` saw them; None when it has none (or not both, as numbers)."""
    reference: Any = (getattr(base, "details", None) or {}).get("drift_reference")
    try:
        fx, fy = (float(v) for v in reference["fiducial_mm"])
        rx, ry = (float(v) for v in reference["reticle_mm"])
    except (TypeError, KeyError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (fx, fy, rx, ry)):
        return None
    return (fx, fy), (rx, ry)


def measure_drift(motion: Any, top: Any, bottom: Any | None, cal: DriftCorrectedCalibration,
                  bottom_centre_px: tuple[float, float] | None, cross_finder: MarkFinder,
                  tip_finder: MarkFinder | None, move_timeout: float, grab_timeout: float,
                  scale: DriftScale = "off") -> DriftMeasurement:
    """One drift check (module doc; ``scale`` one of :data:`SCALE_MODES`); Z must be at
    travel height with no die on the nozzle. DriftCheckError when a mark is not found, or
    when the scale is to be measured and the marks are under :data:`MIN_SCALE_SPAN_MM` apart
    in x."""
    if scale not in SCALE_MODES:
        raise ValueError(f"drift scale must be one of {SCALE_MODES}, got {scale!r}")
    base = cal.base
    reticle = getattr(base, "reticle", None)
    if reticle is None:
        raise DriftCheckError("drift check: the calibration has no reticle position")

    def look(mark: tuple[float, float], what: str) -> _MarkSeen:
        return _look_at_mark(motion, top, cal, mark, what, cross_finder, move_timeout,
                             grab_timeout)

    reference = None
    if scale != "off":
        reference = _drift_reference(base)
        if reference is None:
            raise DriftCheckError(
                "drift check: the calibration has no drift reference of the fiducial and the "
                "reticle (it was made before the axes' scale was checked)",
                remedy='recalibrate (chipcell calibrate), or set [compensation] drift_scale = '
                       '"off", then Unhold')
    fiducial = look(tuple(base.fiducial), "machine fiducial") if reference else None
    seen = look(tuple(reticle), "reticle")
    measured = DriftMeasurement(seen.shift, None, seen.px, None)
    if fiducial is not None and reference is not None:
        span = seen.head[0] - fiducial.head[0]
        if abs(span) < MIN_SCALE_SPAN_MM:
            raise DriftCheckError(
                f"drift check: the fiducial and the reticle are {abs(span):.1f} mm apart in x, "
                f"under the {MIN_SCALE_SPAN_MM:g} mm the axes' scale is measured over",
                remedy='set [compensation] drift_scale = "off" (or move the fiducial)')
        # each mark's move since the reference: the reticle's less the fiducial's is the scale
        moved_r = reference[1][0] - seen.seen[0]
        moved_f = reference[0][0] - fiducial.seen[0]
        sx = (moved_r - moved_f) / span
        sy = sx if scale == "xy" else 0.0
        measured = DriftMeasurement(
            (seen.shift[0] - sx * reticle[0], seen.shift[1] - sy * reticle[1]), None, seen.px,
            None, (sx, sy), seen.shift, fiducial.shift, fiducial.px)
    if bottom is None or bottom_centre_px is None or tip_finder is None:
        return measured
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
    seen_x, seen_y = base.bottom_point(tip[0], tip[1])
    return dataclasses.replace(measured, bottom=(tx - seen_x, ty - seen_y),
                               tip_px=(tip[0], tip[1]))
