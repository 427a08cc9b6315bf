"""The model-free stillness wait of the calibration (:func:`controller.vibration.wait_until_still`),
on fake axes whose readings follow a ringing in the injected clock's time."""

from __future__ import annotations

import math

import pytest

from controller.vibration import StillnessTimeoutError, wait_until_still


class _Clock:
    """Each reading advances time by ``step`` s, as a link answering in ``step`` would."""

    def __init__(self, step: float = 0.002) -> None:
        self.t, self.step = 0.0, step

    def __call__(self) -> float:
        return self.t


class _RingingAxis:
    """Reads ``amplitude * exp(-t / tau) * cos(2 pi f t)`` mm; a reading takes ``clock.step``."""

    def __init__(self, name: str, clock: _Clock, amplitude: float, tau: float = 0.08,
                 f: float = 40.0) -> None:
        self.name, self.clock = name, clock
        self.amplitude, self.tau, self.f = amplitude, tau, f

    def sample_position(self) -> float:
        self.clock.t += self.clock.step
        t = self.clock.t
        return self.amplitude * math.exp(-t / self.tau) * math.cos(2 * math.pi * self.f * t)


def test_returns_once_the_ringing_has_stayed_inside_the_band_for_the_hold() -> None:
    clock = _Clock()
    axes = [_RingingAxis("x", clock, 0.001), _RingingAxis("y", clock, 0.0005, f=35.0)]
    waited = wait_until_still(axes, 0.0002, 0.04, 1.0, 5.0, clock)
    # x's envelope is inside +-0.1 um after tau ln(10) = 0.184 s; a little before that the
    # peaks of one period are already within 0.2 um; the hold of 40 ms comes on top
    assert 0.15 <= waited <= 0.24, waited
    envelope = 0.001 * math.exp(-(clock.t - 0.04) / 0.08)
    assert 2 * envelope <= 0.0002 * 1.2


def test_a_still_axis_waits_only_the_hold() -> None:
    clock = _Clock()
    assert wait_until_still([_RingingAxis("x", clock, 0.0)], 0.0002, 0.04, 1.0, 5.0,
                            clock) == pytest.approx(0.04, abs=0.005)


def test_the_hold_is_machine_time_and_needs_three_readings() -> None:
    clock = _Clock(step=0.01)  # wall s per reading at time scale 10: 0.1 machine s each
    waited = wait_until_still([_RingingAxis("x", clock, 0.0)], 0.0002, 0.04, 10.0, 5.0, clock)
    assert waited == pytest.approx(0.3, abs=0.01)  # three readings of 0.1 s, not 0.04 s


def test_an_axis_that_never_settles_times_out_naming_it() -> None:
    clock = _Clock()
    axes = [_RingingAxis("x", clock, 0.0), _RingingAxis("y", clock, 0.001, tau=1e9)]
    with pytest.raises(StillnessTimeoutError, match="axis y did not come to rest"):
        wait_until_still(axes, 0.0002, 0.04, 1.0, 0.5, clock)
    assert clock.t == pytest.approx(0.5, abs=0.01)


class _CountingAxis:
    """An encoder of 0.1 um counts dithering between two neighbouring counts."""

    def __init__(self, clock: _Clock) -> None:
        self.name, self.clock, self.n = "x", clock, 0

    def sample_position(self) -> float:
        self.clock.t += self.clock.step
        self.n += 1
        return 220.0091 + (0.0001 if self.n % 2 else 0.0)


def test_readings_one_count_apart_pass_a_band_of_one_count() -> None:
    clock = _Clock()
    assert wait_until_still([_CountingAxis(clock)], 0.0001, 0.04, 1.0, 1.0,
                            clock) == pytest.approx(0.04, abs=0.005)
