"""The job's drift checks: when they are due, measured, applied, journaled; a Hold beyond the
limit.

:class:`DriftKeeper` runs between units (``JobContext.between_units``) and at Starting (a
fiducial off by more than the tolerance first gets a check), with the pieces of
:mod:`controller.job.drift` (when a check is due, the measurement, the corrected calibration).
Units mm, K; ``clock`` wall s.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from controller.job.drift import (
    DriftCheckError,
    DriftCorrectedCalibration,
    DriftMonitor,
    measure_drift,
)
from controller.station.states import Command
from controller.vocabulary import FaultClass
from drivers.errors import DriverError

log = logging.getLogger(__name__)


class DriftKeeper:
    """Drift checks of one job on ``ctx`` (a :class:`controller.job.context.JobContext` whose
    ``cal`` is a :class:`DriftCorrectedCalibration`); ``placed`` counts the placed units."""

    def __init__(self, ctx: Any, monitor: DriftMonitor, placed: Callable[[], int],
                 faults: Any, service: Any, clock: Callable[[], float]) -> None:
        self.ctx = ctx
        self.monitor = monitor
        self._placed = placed
        self._faults = faults
        self._service = service
        self._clock = clock

    def between_units(self) -> None:
        """A drift check when one is due: the shifts applied live and journaled; beyond
        ``[compensation] drift_limit_mm``, or a mark not found, Hold with "recalibrate"
        (Unhold checks again)."""
        if not isinstance(self.ctx.cal, DriftCorrectedCalibration):
            return
        temperature = self.read_temperature()
        while True:
            reason = self.monitor.due(self._placed(), temperature)
            if reason is None:
                return
            message = self.measure_now(reason, temperature)
            if message is None:
                return
            self._faults.record(FaultClass.CALIBRATION_DRIFT, message, action="hold")
            self._service.command(Command.HOLD, message)
            self._service.gate("drift_check")
            self.monitor.time_at_check = None  # check again after Unhold
            temperature = self.read_temperature()

    def measure_now(self, reason: str, temperature: float | None = None) -> str | None:
        """Measure the drift now and apply it (journaled as ``drift_update``); None when
        applied, else why not (a mark not found, or beyond ``drift_limit_mm``)."""
        from controller.calibration import find_cross, tip_finder

        ctx, cal = self.ctx, self.ctx.cal
        if not isinstance(cal, DriftCorrectedCalibration):
            return "drift check: the calibration is not drift-corrected"
        t0 = self._clock()
        w, h = ctx.config.geometry.bottom_image_size
        centre = ((w - 1) / 2.0, (h - 1) / 2.0)
        bottom = ctx.station.cameras.get("bottom")
        try:
            found = measure_drift(
                ctx.motion, ctx.station.cameras["top"], bottom, cal,
                centre if bottom is not None else None, find_cross,
                tip_finder(ctx.config.geometry) if bottom is not None else None,
                ctx.settings.timeout("move_to_die"), ctx.settings.grab_timeout,
                scale=ctx.config.compensation.drift_scale)
        except DriftCheckError as exc:
            return f"{exc}; {exc.remedy}"
        self.monitor.checked(self._placed(), temperature)
        top, bottom_mm = found.top, found.bottom or cal.bottom_mm
        # the scale's own part: what it moves the reticle by (taken off the top shift)
        scale_mm = 0.0
        if found.reticle_shift is not None:
            scale_mm = math.hypot(found.reticle_shift[0] - top[0],
                                  found.reticle_shift[1] - top[1])
        total = max(math.hypot(*top), math.hypot(*bottom_mm), scale_mm)
        limit = ctx.config.compensation.drift_limit_mm
        data: dict[str, Any] = {
            "reason": reason, "top_mm": list(top), "bottom_mm": list(bottom_mm),
            "previous_top_mm": list(cal.top_mm), "previous_bottom_mm": list(cal.bottom_mm),
            "temperature_c": temperature, "seconds": (self._clock() - t0) * ctx.time_scale,
            "applied": total <= limit}
        if found.scale is not None:
            data.update(scale_ppm=[v * 1e6 for v in found.scale],
                        reticle_shift_mm=list(found.reticle_shift or ()),
                        fiducial_shift_mm=list(found.fiducial_shift or ()))
        if data["applied"]:
            moved = ((top[0] - cal.top_mm[0]) - (bottom_mm[0] - cal.bottom_mm[0]),
                     (top[1] - cal.top_mm[1]) - (bottom_mm[1] - cal.bottom_mm[1]))
            cal.top_mm, cal.bottom_mm = top, bottom_mm
            feedback = getattr(ctx, "feedback", None)
            if feedback is not None:
                # a site is seen where the top camera's model puts it (+ top shift) and the
                # die is moved against where the up-looking camera's puts it (- bottom shift)
                data["feedback_moved_um"] = list(
                    feedback.model_moved(moved[0] * 1000.0, moved[1] * 1000.0))
        ctx.journal.record_event("drift_update", data=data)
        if data["applied"]:
            return None
        scale = ("" if found.scale is None else
                 f"; the axes' scale {found.scale[0] * 1e6:+.0f} ppm, "
                 f"{scale_mm * 1000:.1f} um at the reticle")
        return (f"drift check: {total * 1000:.1f} um since calibration (top camera "
                f"{top[0] * 1000:+.1f}, {top[1] * 1000:+.1f} um; up-looking camera "
                f"{bottom_mm[0] * 1000:+.1f}, {bottom_mm[1] * 1000:+.1f} um{scale}), over "
                f"the {limit * 1000:g} um limit: recalibrate (chipcell calibrate)")

    def read_temperature(self) -> float | None:
        """The IO board's TEMP_C, or None when it has none, cannot be read, or the
        temperature trigger is off."""
        if not self.ctx.config.compensation.drift_temperature_k:
            return None
        reader = getattr(self.ctx.station.io, "temperature_c", None)
        if reader is None:
            return None
        try:
            return float(reader())
        except DriverError as exc:
            log.info("temperature not read: %s", exc)
            return None
