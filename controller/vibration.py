"""Ring-down measurement of an axis's structural mode, for :mod:`controller.cycle.shaping`.

The axis makes a fast move (the drive's own trapezoid, full acceleration) and its feedback
position is read as fast as the link allows until ``record_s`` machine seconds after the
profile's end. The deflection from the target after the profile's end is fitted with a
decaying cosine ``B exp(-sigma s) cos(w_d s + phi) + c`` (``scipy.optimize.curve_fit``,
started from the zero crossings), which gives the natural frequency, the damping ratio and,
with the move's acceleration steps (:func:`controller.cycle.shaping.residual_amplitude`), the
ringing gain. The move is made once each way (out and back) and the better-resolved fit kept.
The profile's end is timed from the drive's own start, seen on the readings taken on the way
(:func:`start_delay`); the fit is then refined so that the model lies within each reading's
encoder count rather than on it (a ring-down of a few counts is otherwise read high).

:func:`wait_until_still` is the model-free wait of a measurement that needs the stage at rest
(the calibration's grids): the feedback positions are read until each axis has stayed inside a
band for a hold time longer than a period of its mode.

A ring-down needs several position samples per period: at a simulator time scale K the link's
latency is K times longer in machine time, so the measurement refuses (a
:class:`VibrationMeasurementError` naming the sampling) when there are fewer than
``MIN_SAMPLES_PER_PERIOD``; a station then moves on the drives' own profiles.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit, least_squares

from controller.cycle.shaping import StructuralMode, residual_amplitude, trapezoid

MIN_SAMPLES_PER_PERIOD = 6
MIN_CYCLES = 3  # zero crossings / 2 seen in the record
MIN_R2 = 0.8


class VibrationMeasurementError(RuntimeError):
    """The ring-down could not be measured or fitted; the message says why."""


@dataclass(frozen=True)
class RingdownFit:
    """A fitted ring-down: ``mode`` (gain left 0 until the move is known), the envelope
    ``amplitude`` at the profile's end (units), the fit's ``r2`` and ``samples_per_period``."""

    frequency_hz: float
    damping_ratio: float
    amplitude: float
    r2: float
    samples_per_period: float


def _model(s: np.ndarray, b: float, sigma: float, wd: float, phi: float, c: float
           ) -> np.ndarray:
    return np.asarray(b * np.exp(-sigma * s) * np.cos(wd * s + phi) + c)


def fit_ringdown(s: np.ndarray, deflection: np.ndarray) -> RingdownFit:
    """Fit ``deflection`` (units) at times ``s`` (machine s since the profile's end) with a
    decaying cosine. VibrationMeasurementError when the record is too short, too coarse or
    not a ring-down."""
    s = np.asarray(s, dtype=np.float64)
    x = np.asarray(deflection, dtype=np.float64)
    if s.size < 12 or s.size != x.size:
        raise VibrationMeasurementError(f"ring-down: {s.size} samples, need >= 12")
    centred = x - np.median(x[-max(3, x.size // 5):])
    sign = np.signbit(centred)
    crossings = np.nonzero(sign[1:] != sign[:-1])[0]
    if crossings.size:  # from the first crossing on: a drive that started late is still
        first = int(crossings[0]) + 1  # arriving before it, which is not ringing
        s, x, centred = s[first:], x[first:], centred[first:]
        crossings = crossings[1:] - first
    if crossings.size < 2 * MIN_CYCLES:
        raise VibrationMeasurementError(
            f"ring-down: {crossings.size} zero crossings in {s[-1] - s[0]:.3f} s, need "
            f"{2 * MIN_CYCLES} (no oscillation above the position resolution?)")
    half = float(np.median(np.diff(s[crossings])))
    period0 = 2.0 * half
    per_period = period0 / float(np.median(np.diff(s)))
    if per_period < MIN_SAMPLES_PER_PERIOD:
        raise VibrationMeasurementError(
            f"ring-down: {per_period:.1f} position samples per {period0 * 1e3:.1f} ms period, "
            f"need >= {MIN_SAMPLES_PER_PERIOD} (the link is too slow for this mode; at a "
            "simulator time scale > 1 every read takes that many times longer)")
    b0 = float(np.max(np.abs(centred[: max(3, int(per_period))])))
    p0 = (b0, 1.0 / max(s[-1] - s[0], 1e-3), 2.0 * math.pi / period0, 0.0, 0.0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", OptimizeWarning)
            params, _ = curve_fit(_model, s, centred, p0=p0, maxfev=5000)
    except (RuntimeError, OptimizeWarning, ValueError) as exc:
        raise VibrationMeasurementError(f"ring-down: the decaying-cosine fit failed ({exc})"
                                        ) from exc
    params = _within_counts(s, centred, params, resolution(x))
    b, sigma, wd, _, _ = (float(v) for v in params)
    resid = centred - _model(s, *params)
    total = float(np.sum((centred - centred.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid ** 2)) / total if total > 0 else 0.0
    if r2 < MIN_R2 or not (sigma > 0 and wd > 0) or sigma / math.hypot(wd, sigma) > 0.5:
        raise VibrationMeasurementError(
            f"ring-down: no decaying oscillation fits (R^2 {r2:.2f}, decay {sigma:.3g} 1/s)")
    w = math.hypot(wd, sigma)
    return RingdownFit(frequency_hz=w / (2.0 * math.pi), damping_ratio=sigma / w,
                       amplitude=abs(b), r2=r2,
                       samples_per_period=2.0 * math.pi / wd / float(np.median(np.diff(s))))


def resolution(readings: np.ndarray) -> float:
    """The readings' step (units): the least difference between two distinct values; 0 when
    fewer than two are distinct."""
    values = np.unique(np.asarray(readings, dtype=np.float64))
    if values.size < 2:
        return 0.0
    steps = np.diff(values)
    # distinct counts converted to units differ by float rounding below 1e-9 of the value
    steps = steps[steps > 1e-9 * max(1.0, float(np.max(np.abs(values))))]
    return float(steps.min()) if steps.size else 0.0


def _within_counts(s: np.ndarray, centred: np.ndarray, params: np.ndarray, step: float
                   ) -> np.ndarray:
    """Refit so that the model need only lie within each reading's count (half a ``step``
    either way), not on it: an encoder rounds the tail of a ring-down whose amplitude is a few
    counts to a flat line, which plain least squares reads as a faster decay and a larger
    envelope at the start (+9 % envelope and +12 % damping at 3.5 counts of amplitude). No
    change when ``step`` is 0 (readings not quantised)."""
    if step <= 0.0:
        return params
    half = 0.5 * step

    def outside(p: np.ndarray) -> np.ndarray:
        r = _model(s, *p) - centred
        return np.asarray(np.sign(r) * np.maximum(np.abs(r) - half, 0.0))

    try:
        fit = least_squares(outside, params, method="trf", max_nfev=2000)
    except (ValueError, np.linalg.LinAlgError):
        return params
    return np.asarray(fit.x) if fit.success else params


def mode_from_fit(fit: RingdownFit, distance: float, velocity: float, accel: float
                  ) -> StructuralMode:
    """The mode with its gain: the fitted envelope over the envelope a unit gain gives for
    the move that excited it."""
    unit = residual_amplitude(StructuralMode(fit.frequency_hz, fit.damping_ratio, 1.0),
                              distance, velocity, accel)
    if unit <= 0:
        raise VibrationMeasurementError("ring-down: the move excites no ringing")
    return StructuralMode(fit.frequency_hz, fit.damping_ratio, fit.amplitude / unit)


def _profile_time(travelled: np.ndarray, distance: float, velocity: float, accel: float
                  ) -> np.ndarray:
    """Time into a rest-to-rest trapezoid of ``|distance|`` (s) at which it has covered
    ``travelled`` (units, 0..|distance|)."""
    d = abs(distance)
    ramp, cruise = trapezoid(d, velocity, accel)
    ramp_d, peak = 0.5 * accel * ramp * ramp, accel * ramp
    x = np.clip(travelled, 0.0, d)
    return np.where(x <= ramp_d, np.sqrt(2.0 * x / accel),
                    np.where(x <= d - ramp_d, ramp + (x - ramp_d) / max(peak, 1e-300),
                             2.0 * ramp + cruise - np.sqrt(2.0 * np.maximum(d - x, 0.0)
                                                           / accel)))


def start_delay(t: np.ndarray, position: np.ndarray, start: float, target: float,
                velocity: float, accel: float) -> float:
    """Machine s from the command to the drive's start (>= 0): the median over readings
    taken on the way (5-95 % of the travel, where the profile is steep against the ringing)
    of their time less the profile's time to that point; 0 when fewer than three readings
    fell on the way (the profile passed between reads)."""
    distance = target - start
    if distance == 0.0:
        return 0.0
    travelled = (np.asarray(position, dtype=np.float64) - start) * math.copysign(1.0, distance)
    on_way = (travelled > 0.05 * abs(distance)) & (travelled < 0.95 * abs(distance))
    if np.count_nonzero(on_way) < 3:
        return 0.0
    lag = np.asarray(t, dtype=np.float64)[on_way] - _profile_time(
        travelled[on_way], distance, velocity, accel)
    return max(0.0, float(np.median(lag)))


def record_move(axis: Any, target: float, velocity: float, accel: float, time_scale: float,
                record_s: float, timeout_s: float,
                clock: Callable[[], float] = time.monotonic) -> tuple[np.ndarray, np.ndarray]:
    """Move ``axis`` to ``target`` and read its position until ``record_s`` machine s after
    the profile's end: (machine s since the profile's end, deflection from the target).

    The profile's end is timed from the drive's own start (:func:`start_delay`, seen on the
    readings taken on the way), not from the command: a drive that starts a few ms late
    (a loaded link, several SDO writes before the controlword) would otherwise put the
    envelope at the end exp(sigma * delay) too high."""
    start = float(axis.position)
    ramp, cruise = trapezoid(target - start, velocity, accel)
    profile = 2.0 * ramp + cruise
    t0 = clock()
    axis.move_to(target, velocity, accel)
    end = t0 + (profile + record_s) / time_scale
    read = getattr(axis, "sample_position", None)  # a fresh reading, not a cached one
    if not callable(read):
        def read() -> float:
            return float(axis.position)
    times, values = [], []
    while True:
        before = clock()
        if before >= end:
            break
        if before - t0 > timeout_s:
            raise VibrationMeasurementError(f"ring-down of {axis.name}: timed out")
        value = read()
        times.append(((before + clock()) / 2.0 - t0) * time_scale)
        values.append(value)
    axis.wait_in_position(timeout_s)
    t, p = np.array(times), np.array(values)
    s = t - start_delay(t, p, start, target, velocity, accel) - profile
    keep = s >= 0.001
    return s[keep], p[keep] - target


#: ring-down moves are made at these fractions of the travel, out and back: a move whose
#: profile happens to be tuned to the mode hardly rings, a second length does
TRAVEL_FRACTIONS = (1.0, 0.63)


def measure_mode(axis: Any, distance: float, velocity: float, accel: float,
                 time_scale: float = 1.0, record_s: float = 0.4, timeout_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic
                 ) -> tuple[StructuralMode, RingdownFit]:
    """Ring down ``axis`` out by ``distance`` (and a shorter move) and back; the mode of the
    best fit (the largest envelope against the same position resolution).
    VibrationMeasurementError when none fits."""
    here = float(axis.position)
    fits: list[tuple[RingdownFit, StructuralMode]] = []
    errors: list[str] = []
    legs = [(here + k * distance, k * distance) for k in TRAVEL_FRACTIONS]
    for target, travel in [leg for out in legs for leg in (out, (here, out[1]))]:
        try:
            s, x = record_move(axis, target, velocity, accel, time_scale, record_s, timeout_s,
                               clock)
            fit = fit_ringdown(s, x)
            fits.append((fit, mode_from_fit(fit, travel, velocity, accel)))
        except VibrationMeasurementError as exc:
            errors.append(str(exc))
            axis.move_to(target)  # the record ended early or did not fit: be there anyway
            axis.wait_in_position(timeout_s)
    if not fits:
        raise VibrationMeasurementError(f"axis {axis.name}: {'; '.join(dict.fromkeys(errors))}")
    fit, mode = max(fits, key=lambda pair: pair[0].amplitude)
    return mode, fit


class StillnessTimeoutError(VibrationMeasurementError):
    """The axes did not come to rest within the band in time; the message names the axis."""


def wait_until_still(axes: list[Any], band: float, hold_s: float, time_scale: float,
                     timeout_s: float, clock: Callable[[], float] = time.monotonic,
                     min_samples: int = 3) -> float:
    """Read the feedback position of every axis until each has stayed within ``band`` (units,
    peak to peak) for ``hold_s`` machine s over at least ``min_samples`` readings; returns the
    machine s waited. :class:`StillnessTimeoutError` after ``timeout_s`` wall s.

    The drives report in position once inside their window; the frame rings on inside it
    (a frame exposed then is off by up to the window). Polling is as fast as the link answers:
    at a simulator time scale K the readings are K times sparser in machine time, and the wait
    is correspondingly coarse (the software's own latency then lets the ringing decay)."""
    readers = []
    for axis in axes:
        read = getattr(axis, "sample_position", None)  # a fresh reading, not a cached one
        readers.append(read if callable(read) else (lambda a=axis: float(a.position)))
    t0 = clock()
    history: list[list[tuple[float, float]]] = [[] for _ in axes]
    while True:
        for reader, seen in zip(readers, history, strict=True):
            value = float(reader())
            seen.append((clock(), value))
        now = clock()
        settled = True
        for seen in history:
            # drop readings older than the hold, keeping one at or before its start and at
            # least min_samples
            while len(seen) > min_samples and (now - seen[1][0]) * time_scale >= hold_s:
                seen.pop(0)
            values = [v for _, v in seen]
            # readings a whole band apart pass: quantised counts differ by float rounding
            slack = 1e-9 * max(1.0, abs(values[-1]))
            if ((now - seen[0][0]) * time_scale < hold_s or len(seen) < min_samples
                    or max(values) - min(values) > band + slack):
                settled = False
        if settled:
            return (clock() - t0) * time_scale
        if clock() - t0 > timeout_s:
            worst = max(range(len(axes)), key=lambda i: max(v for _, v in history[i])
                        - min(v for _, v in history[i]))
            values = [v for _, v in history[worst]]
            raise StillnessTimeoutError(
                f"axis {axes[worst].name} did not come to rest within {band:g} for {hold_s:g} s "
                f"in {timeout_s:g} s (last spread {max(values) - min(values):.6g})")
