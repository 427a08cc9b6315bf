"""Predicted ringing (controller.cycle.ringing) against an independent integration of the mode
x'' + 2 zeta w x' + w^2 x = -gain w^2 a(t), and the still waits of controller.cycle.motion."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from controller.cycle.motion import AxisProfile, Motion
from controller.cycle.ringing import RingingHistory
from controller.cycle.shaping import StructuralMode, still_windows, trapezoid
from drivers.errors import MotionTimeout

MODE = StructuralMode(frequency_hz=35.0, damping_ratio=0.05, gain_s2=0.12 / (2 * math.pi * 35) ** 2)
STILL = 0.0002  # mm


def integrate(mode: StructuralMode, moves: Sequence[tuple[float, float, float, float]],
              until: float, dt: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """(t, deflection) for trapezoids (start s, distance, v, a), semi-implicit Euler."""
    w = 2 * math.pi * mode.frequency_hz
    k = mode.gain_s2 * w * w
    phases = []
    for t0, d, v, a in moves:
        ramp, cruise = trapezoid(d, v, a)
        phases.append((t0, t0 + ramp, t0 + ramp + cruise, t0 + 2 * ramp + cruise,
                       math.copysign(a, d)))
    x = xd = 0.0
    n = int(until / dt)
    xs = np.empty(n)
    for i in range(n):
        t = i * dt
        acc = 0.0
        for t0, t1, t2, t3, a in phases:
            if t0 <= t < t1:
                acc += a
            elif t2 <= t < t3:
                acc -= a
        xdd = -k * acc - 2 * mode.damping_ratio * w * xd - w * w * x
        xd += xdd * dt
        x += xd * dt
        xs[i] = x
    return np.arange(n) * dt, xs


def test_the_envelope_is_the_integrated_ringings_after_a_move() -> None:
    history = RingingHistory(MODE)
    history.add_move(0.0, 12.0, 400.0, 4000.0)
    t, x = integrate(MODE, [(0.0, 12.0, 400.0, 4000.0)], history.end + 0.5)
    after = t >= history.end
    envelope = np.array([history.envelope(float(s)) for s in t[after][::50]])
    assert np.all(np.abs(x[after][::50]) <= envelope * 1.03 + 1e-9)
    # and tight: the peaks of the integrated ringing reach it
    back = np.abs(x[after]) * np.exp(MODE.sigma * (t[after] - history.end))
    assert float(back.max()) == pytest.approx(history.envelope(history.end), rel=0.05)


def test_still_from_is_when_the_integrated_ringing_stays_inside() -> None:
    history = RingingHistory(MODE)
    history.add_move(0.0, 12.0, 400.0, 4000.0)
    still = history.still_from(STILL)
    t, x = integrate(MODE, [(0.0, 12.0, 400.0, 4000.0)], still + 0.2)
    outside = t[np.abs(x) > STILL]
    last_out = float(outside.max())
    # inside from the predicted time on, and not long before it (within one period)
    assert last_out <= still
    assert last_out > still - MODE.damped_period
    assert still > history.end + 0.1  # the 1 um in-position window would not have waited this


def test_two_legs_add_up() -> None:
    """A one-sided approach: a leg to 20 um short of the target, then the final leg at its
    profile's end while the leg still rings; the prediction sums both."""
    leg = (0.0, 5.0, 400.0, 4000.0)
    ramp, cruise = trapezoid(5.0, 400.0, 4000.0)
    final = (2 * ramp + cruise, 0.02, 400.0, 4000.0)
    history = RingingHistory(MODE)
    history.add_move(*leg)
    history.add_move(*final)
    t, x = integrate(MODE, [leg, final], history.end + 0.4)
    after = t >= history.end
    back = np.abs(x[after]) * np.exp(MODE.sigma * (t[after] - history.end))
    assert float(back.max()) == pytest.approx(history.envelope(history.end), rel=0.05)
    alone = RingingHistory(MODE)
    alone.add_move(0.0, 0.02, 400.0, 4000.0)
    assert history.envelope(history.end) > 3 * alone.envelope(alone.end)


def test_a_profile_replaced_before_its_end_no_longer_counts() -> None:
    history = RingingHistory(MODE)
    history.add_move(0.0, 12.0, 400.0, 4000.0)
    history.add_move(0.01, 1.0, 400.0, 4000.0)  # during the first's acceleration
    assert all(t <= 0.01 or t >= 0.01 for t, _ in history.steps)
    assert min(t for t, _ in history.steps) == 0.0
    assert sum(1 for t, _ in history.steps if t > 0.01) == 3  # only the new move's future


def test_bad_windows_and_the_per_axis_windows() -> None:
    with pytest.raises(ValueError, match="still window"):
        RingingHistory(MODE).still_from(0.0)
    assert RingingHistory(MODE).still_from(0.001) == -math.inf
    modes = {"x": MODE, "y": MODE, "z": MODE, "theta": MODE}
    assert still_windows(0.2, 0.002, modes) == {"x": 0.0002, "y": 0.0002, "theta": 0.002}
    assert still_windows(0.0, 0.002, {"x": MODE, "theta": MODE}) == {"theta": 0.002}
    assert still_windows(0.2, 0.002, {}) == {}


class FakeTime:
    def __init__(self) -> None:
        self.now = 100.0

    def clock(self) -> float:
        return self.now

    def pause(self, seconds: float) -> bool:
        self.now += seconds
        return False


class Axis:
    def __init__(self, name: str) -> None:
        self.name, self.position = name, 0.0


def motion_for(time: FakeTime, windows: dict[str, float]) -> Motion:
    axes = {"x": Axis("x"), "y": Axis("y")}

    def together(targets: dict[Axis, float], rates: dict[Axis, tuple[float, float]]) -> None:
        for axis, t in targets.items():
            axis.position = t

    motion = Motion(axes, {n: AxisProfile(400.0, 4000.0) for n in axes}, together,
                    lambda *a, **k: None, clock=time.clock)
    motion.pause = time.pause
    motion.modes, motion.windows = {"y": MODE}, {"y": 0.001}
    motion.shaping = False  # the drives' own trapezoid: the ringing is largest
    motion.still_windows = windows
    return motion


def test_a_still_move_waits_for_the_predicted_ringing_and_books_it() -> None:
    time = FakeTime()
    motion = motion_for(time, {"y": STILL})
    start = time.now
    motion.move({"x": 3.0, "y": 12.0}, "move_to_site", 5.0, still=True)
    expected = RingingHistory(MODE)
    expected.add_move(start, 12.0, 400.0, 4000.0)
    assert time.now == pytest.approx(expected.still_from(STILL))
    booked = motion.ledger.take()
    profile = max(AxisProfile(400.0, 4000.0).move_time(d) for d in (3.0, 12.0))
    still = expected.still_from(STILL) - start - profile
    assert booked["still:move_to_site"] == pytest.approx(still)
    assert booked["settle:move_to_site"] >= booked["still:move_to_site"] - 1e-9


def test_a_plain_move_or_no_still_window_does_not_wait() -> None:
    for windows, still in (({"y": STILL}, False), ({}, True)):
        time = FakeTime()
        motion = motion_for(time, windows)
        motion.move({"y": 12.0}, "move_to_die", 5.0, still=still)
        assert time.now == 100.0


def test_a_release_waits_for_the_earlier_moves_ringing_only_as_long_as_needed() -> None:
    time = FakeTime()
    motion = motion_for(time, {"y": STILL})
    motion.move({"y": 12.0}, "move_to_place", 5.0)
    waited = motion.wait_still(("x", "y"), "place", 5.0)
    assert waited > 0.1
    assert motion.ledger.seconds["settle:place"] == pytest.approx(waited)
    assert motion.wait_still(("x", "y"), "place", 5.0) == 0.0  # already still


def test_a_still_wait_beyond_the_timeout_is_a_motion_timeout() -> None:
    time = FakeTime()
    motion = motion_for(time, {"y": STILL})
    motion.move({"y": 12.0}, "move_to_place", 5.0)
    with pytest.raises(MotionTimeout, match="still window"):
        motion.wait_still(("y",), "place", 0.05)
    assert time.now == pytest.approx(100.05)  # it waited the time it had, then failed
