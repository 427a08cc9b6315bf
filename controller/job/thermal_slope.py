"""Between drift checks, the drift follows the IO board's temperature.

A drift check (:mod:`controller.job.drift`) measures the two camera shifts at one temperature.
The machine goes on warming until the next check, so the shifts drift by up to the check's
temperature trigger times their slope (3.6 um/K for the camera-to-nozzle offset on the demo
machine, so 1.8 um at 0.5 K) and the post-place feedback chases a saw-tooth. A machine's
thermal drift is close to linear in its temperature over a kelvin, so :class:`ThermalSlope`
keeps the slope (mm/K, per shift and axis) between the last two checks that were at least
``min_delta_k`` apart, and predicts the shifts at the temperature read before each unit:

    shift(T) = shift_at_last_check + slope * (T - T_at_last_check),

with ``T - T_at_last_check`` clamped to ``max_extrapolation_k`` and each slope to
``max_slope_mm_per_k``. No slope yet (one check, or the checks too close in temperature): the
last check's shifts. Pure; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Shifts = tuple[tuple[float, float], tuple[float, float]]  # (top, bottom) mm


@dataclass
class ThermalSlope:
    """Slope of the drift shifts against temperature from the checks; see the module doc."""

    min_delta_k: float = 0.3
    max_extrapolation_k: float = 1.0
    max_slope_mm_per_k: float = 0.02
    #: (temperature C, (top, bottom) shifts mm) of the last check
    last: tuple[float, Shifts] | None = None
    #: mm/K: (top x, top y, bottom x, bottom y)
    slope: tuple[float, float, float, float] | None = None
    _anchor: tuple[float, Shifts] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (self.min_delta_k > 0 and self.max_extrapolation_k >= 0
                and self.max_slope_mm_per_k >= 0):
            raise ValueError("min_delta_k must be > 0, max_extrapolation_k and "
                             "max_slope_mm_per_k >= 0")

    def checked(self, temperature_c: float, shifts: Shifts) -> None:
        """A check measured ``shifts`` at ``temperature_c``; the slope is renewed from the
        anchor (the last check at least ``min_delta_k`` away) when there is one."""
        anchor = self._anchor
        if anchor is not None and abs(temperature_c - anchor[0]) >= self.min_delta_k:
            dt = temperature_c - anchor[0]
            now, then = _flat(shifts), _flat(anchor[1])
            limit = self.max_slope_mm_per_k
            s = [max(-limit, min(limit, (a - b) / dt)) for a, b in zip(now, then, strict=True)]
            self.slope = (s[0], s[1], s[2], s[3])
            self._anchor = (temperature_c, shifts)
        elif anchor is None:
            self._anchor = (temperature_c, shifts)
        self.last = (temperature_c, shifts)

    def predict(self, temperature_c: float) -> Shifts | None:
        """The shifts at ``temperature_c`` (None before the first check)."""
        if self.last is None:
            return None
        t0, shifts = self.last
        if self.slope is None:
            return shifts
        dt = max(-self.max_extrapolation_k, min(self.max_extrapolation_k, temperature_c - t0))
        f = _flat(shifts)
        p = [v + k * dt for v, k in zip(f, self.slope, strict=True)]
        return ((p[0], p[1]), (p[2], p[3]))


def _flat(shifts: Shifts) -> tuple[float, float, float, float]:
    (tx, ty), (bx, by) = shifts
    return (tx, ty, bx, by)
