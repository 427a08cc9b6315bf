"""Vibration-aware trapezoids (controller.cycle.shaping), checked against an independent
numerical integration of the mode x'' + 2 zeta w x' + w^2 x = -gain w^2 a(t)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.cycle.motion import AxisProfile, Motion
from controller.cycle.shaping import (
    StructuralMode,
    modes_from_details,
    residual_amplitude,
    settle_time,
    shape,
    shaping_from,
    trapezoid,
)

MODE = StructuralMode(frequency_hz=40.0, damping_ratio=0.05, gain_s2=0.12 / (2 * math.pi * 40) ** 2)
WINDOW = 0.001  # mm


def ode_deflection(mode: StructuralMode, distance: float, v: float, a: float,
                   after_s: float = 0.6, dt: float = 2e-5) -> tuple[np.ndarray, np.ndarray]:
    """(time since the profile's end, deflection) by semi-implicit Euler integration."""
    ramp, cruise = trapezoid(distance, v, a)
    end = 2 * ramp + cruise
    w = 2 * math.pi * mode.frequency_hz
    k = mode.gain_s2 * w * w
    x = xd = 0.0
    ts, xs = [], []
    t = 0.0
    while t < end + after_s:
        acc = a if t < ramp else (0.0 if t < ramp + cruise else (-a if t < end else 0.0))
        xdd = -k * acc - 2 * mode.damping_ratio * w * xd - w * w * x
        xd += xdd * dt
        x += xd * dt
        t += dt
        if t >= end:
            ts.append(t - end)
            xs.append(x)
    return np.array(ts), np.array(xs)


def settle_by_ode(distance: float, v: float, a: float) -> float:
    s, x = ode_deflection(MODE, distance, v, a)
    outside = np.nonzero(np.abs(x) >= WINDOW)[0]
    return float(s[outside[-1]]) if outside.size else 0.0


@pytest.mark.parametrize("distance", [0.2, 2.0, 12.0])
def test_residual_amplitude_bounds_the_integrated_ringing(distance: float) -> None:
    s, x = ode_deflection(MODE, distance, 400.0, 4000.0)
    predicted = residual_amplitude(MODE, distance, 400.0, 4000.0)
    envelope = np.abs(x) * np.exp(MODE.sigma * s)  # back to the profile's end
    assert predicted == pytest.approx(float(envelope.max()), rel=0.06)


@pytest.mark.parametrize("distance", [0.05, 0.7, 2.0, 5.0])
def test_a_shaped_short_move_ends_inside_the_window(distance: float) -> None:
    plain = settle_by_ode(distance, 400.0, 4000.0)
    shaped = shape(distance, 400.0, 4000.0, MODE, WINDOW)
    assert shaped.velocity <= 400.0 and shaped.accel <= 4000.0
    assert plain > 0.05  # the drive's own trapezoid rings for more than 50 ms
    assert settle_by_ode(distance, shaped.velocity, shaped.accel) <= 0.005
    ramp, cruise = trapezoid(distance, 400.0, 4000.0)
    assert shaped.total_s < 2 * ramp + cruise + plain


def test_shape_never_loses_against_the_drives_own_profile() -> None:
    for distance in np.linspace(0.01, 60.0, 97):
        own = shape(float(distance), 400.0, 4000.0, None, WINDOW)
        shaped = shape(float(distance), 400.0, 4000.0, MODE, WINDOW)
        own_total = own.profile_s + settle_time(MODE, float(distance), 400.0, 4000.0, WINDOW)
        assert shaped.total_s <= own_total + 1e-9


def test_without_a_mode_the_drives_profile_is_kept() -> None:
    move = shape(10.0, 400.0, 4000.0, None, WINDOW)
    assert (move.velocity, move.accel, move.settle_s) == (400.0, 4000.0, 0.0)
    assert move.profile_s == pytest.approx(AxisProfile(400.0, 4000.0).move_time(10.0))
    with pytest.raises(ValueError, match="window"):
        shape(1.0, 400.0, 4000.0, MODE, 0.0)


def test_bad_modes_are_refused() -> None:
    with pytest.raises(ValueError, match="damping_ratio"):
        StructuralMode(40.0, 1.2, 1e-6)
    with pytest.raises(ValueError, match="frequency_hz"):
        StructuralMode(0.0, 0.05, 1e-6)


def test_calibration_details_give_modes_and_windows() -> None:
    details = {"vibration": {"x": MODE.to_dict(), "y": {"not_measured": "too coarse"},
                             "theta": {"frequency_hz": "bad"}}}

    class Axis:
        tolerance = 0.002

    assert set(modes_from_details(details["vibration"])) == {"x"}
    modes, windows = shaping_from(details, {"x": Axis(), "y": Axis()})
    assert modes == {"x": MODE} and windows == {"x": 0.002}


def test_motion_commands_and_books_the_shaped_rates() -> None:
    sent: list[dict[str, tuple[float, float]]] = []

    class Axis:
        def __init__(self, name: str) -> None:
            self.name, self.position = name, 0.0

        def move_to(self, target: float, *_: float) -> None:
            self.position = target

    axes = {"x": Axis("x"), "y": Axis("y")}

    def together(targets: dict[Axis, float], rates: dict[Axis, tuple[float, float]]) -> None:
        sent.append({a.name: r for a, r in rates.items()})
        for axis, t in targets.items():
            axis.move_to(t)

    motion = Motion(axes, {n: AxisProfile(400.0, 4000.0) for n in axes}, together,
                    lambda *a, **k: None, clock=lambda: 0.0)
    motion.modes, motion.windows = {"x": MODE}, {"x": WINDOW}
    motion.move({"x": 0.7, "y": 0.7}, "move_to_pick", 1.0)
    expected = shape(0.7, 400.0, 4000.0, MODE, WINDOW)
    assert sent == [{"x": (expected.velocity, expected.accel)}]  # y has no mode: its own
    booked = motion.ledger.take()["move_to_pick"]
    assert booked == pytest.approx(max(expected.profile_s,
                                       AxisProfile(400.0, 4000.0).move_time(0.7)))
