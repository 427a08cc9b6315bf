"""Ring-down measurement (controller.vibration): the fit on synthetic records, and the
measurement against a fake axis whose feedback rings like a second-order mode (injected
clock: each read advances it by the link's latency)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.cycle.shaping import StructuralMode, residual_amplitude, trapezoid
from controller.vibration import VibrationMeasurementError, fit_ringdown, measure_mode

TRUE = StructuralMode(frequency_hz=35.0, damping_ratio=0.05, gain_s2=2.5e-6)


def ringdown(s: np.ndarray, amplitude: float, mode: StructuralMode = TRUE,
             phase: float = 0.4) -> np.ndarray:
    wd = 2 * math.pi / mode.damped_period
    return amplitude * np.exp(-mode.sigma * s) * np.cos(wd * s + phase)


def test_fit_recovers_the_mode_from_a_quantised_noisy_record() -> None:
    rng = np.random.default_rng(7)
    s = np.sort(rng.uniform(0.001, 0.4, 300))
    x = ringdown(s, 0.012) + rng.normal(0, 0.00005, s.size)
    x = np.round(x / 1e-4) * 1e-4  # 0.1 um encoder counts
    fit = fit_ringdown(s, x)
    assert fit.frequency_hz == pytest.approx(35.0, rel=0.01)
    assert fit.damping_ratio == pytest.approx(0.05, rel=0.1)
    assert fit.amplitude == pytest.approx(0.012, rel=0.1)


def test_a_ring_down_of_a_few_encoder_counts_is_not_read_high() -> None:
    """3.5 counts of amplitude (realistic theta: 0.0035 deg on 0.001 deg counts): rounding
    flattens the tail, which a plain least-squares fit read as +9 % envelope and +12 %
    damping (median of the records that fit)."""
    rng = np.random.default_rng(11)
    mode = StructuralMode(frequency_hz=50.0, damping_ratio=0.08, gain_s2=1.0)
    amplitude, envelopes, dampings = 3.5e-3, [], []
    for _ in range(30):
        s = np.sort(rng.uniform(0.001, 0.4, 1200))
        x = ringdown(s, amplitude, mode, phase=float(rng.uniform(0, 2 * math.pi)))
        x = np.round(x / 1e-3 + rng.uniform(-0.5, 0.5)) * 1e-3  # counts, any offset
        try:
            fit = fit_ringdown(s, x)
        except VibrationMeasurementError:
            continue  # a few records are refused: the crossings of a 3-count signal
        envelopes.append(fit.amplitude / amplitude)
        dampings.append(fit.damping_ratio / 0.08)
    assert len(envelopes) >= 12
    assert float(np.median(envelopes)) == pytest.approx(1.0, abs=0.03)
    assert float(np.median(dampings)) == pytest.approx(1.0, abs=0.04)


def test_too_coarse_sampling_is_refused_naming_it() -> None:
    s = np.arange(0.001, 0.4, 0.006)  # ~4.8 samples per 28.6 ms period
    with pytest.raises(VibrationMeasurementError, match="samples per"):
        fit_ringdown(s, ringdown(s, 0.012))


def test_no_oscillation_is_refused() -> None:
    s = np.arange(0.001, 0.4, 0.001)
    with pytest.raises(VibrationMeasurementError, match="zero crossings"):
        fit_ringdown(s, 0.003 * np.exp(-s / 0.05))


class RingingAxis:
    """Feedback = commanded trapezoid + the mode's response to its acceleration steps; each
    read takes ``latency_s`` wall s, machine time runs ``time_scale`` times faster, and the
    drive starts ``delay_s`` machine s after the command."""

    name = "y"

    def __init__(self, clock: list[float], latency_s: float, time_scale: float = 1.0,
                 delay_s: float = 0.0) -> None:
        self.clock, self.latency, self.scale = clock, latency_s, time_scale  # wall s
        self.delay = delay_s
        self.start, self.target, self.t0, self.v, self.a = 0.0, 0.0, 0.0, 1.0, 1.0

    def move_to(self, target: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        self.start, self.target = self._at(self.clock[0] * self.scale), target
        self.t0 = self.clock[0] * self.scale + self.delay
        self.v, self.a = velocity or 400.0, accel or 4000.0

    def _at(self, t: float) -> float:
        d = self.target - self.start
        ramp, cruise = trapezoid(d, self.v, self.a)
        end = 2 * ramp + cruise
        tau = t - self.t0
        if tau <= 0:
            return self.start
        a = math.copysign(self.a, d)
        steps = ((0.0, a), (ramp, -a), (ramp + cruise, -a), (end, a))
        # the commanded profile: the double integral of the acceleration steps so far
        path = self.start + sum(da * (tau - tk) ** 2 / 2 for tk, da in steps if tk < tau)
        p = complex(-TRUE.sigma, 2 * math.pi / TRUE.damped_period)
        z = TRUE.damping_ratio
        c = z / math.sqrt(1 - z * z)
        # each step's transient (its static lag left out: the steps' lags cancel at the end)
        ring = TRUE.gain_s2 * sum(da * ((1 - 1j * c) * np.exp(p * (tau - tk))).real
                                  for tk, da in steps if tk < tau)
        return float(path + ring)

    @property
    def position(self) -> float:
        self.clock[0] += self.latency
        return self._at(self.clock[0] * self.scale)  # the mode rings in machine time

    def wait_in_position(self, timeout: float, cancel: object = None) -> None:
        self.clock[0] += 0.5


def test_measure_mode_finds_the_axis_mode_and_gain() -> None:
    clock = [100.0]
    axis = RingingAxis(clock, latency_s=0.0008)
    mode, fit = measure_mode(axis, 10.0, 400.0, 4000.0, time_scale=1.0,
                             clock=lambda: clock[0])
    assert mode.frequency_hz == pytest.approx(35.0, rel=0.01)
    assert mode.damping_ratio == pytest.approx(0.05, rel=0.05)
    assert mode.gain_s2 == pytest.approx(TRUE.gain_s2, rel=0.05)
    assert fit.amplitude == pytest.approx(max(
        residual_amplitude(TRUE, k * 10.0, 400.0, 4000.0) for k in (1.0, 0.63)), rel=0.05)
    assert axis.position == pytest.approx(0.0, abs=1e-4)  # left where it started


def test_a_drive_that_starts_late_is_timed_from_its_own_start() -> None:
    """20 ms from the command to the drive's start (a loaded link): timed from the command,
    the envelope at the profile's end reads exp(sigma * 0.02) = 25 % high."""
    clock = [100.0]
    axis = RingingAxis(clock, latency_s=0.0008, delay_s=0.02)
    mode, _ = measure_mode(axis, 10.0, 400.0, 4000.0, time_scale=1.0, clock=lambda: clock[0])
    assert mode.frequency_hz == pytest.approx(35.0, rel=0.01)
    assert mode.gain_s2 == pytest.approx(TRUE.gain_s2, rel=0.05)


def test_measure_mode_on_a_slow_link_says_so() -> None:
    clock = [0.0]
    axis = RingingAxis(clock, latency_s=0.0008, time_scale=8.0)
    with pytest.raises(VibrationMeasurementError, match="link is too slow"):
        measure_mode(axis, 10.0, 400.0, 4000.0, time_scale=8.0, clock=lambda: clock[0])
