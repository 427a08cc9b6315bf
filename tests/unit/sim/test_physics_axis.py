"""Axis error models on a manual clock: settling (against a numerical solution of its ODE),
servo lag, in-position only inside the window for the window time, backlash; all off = the
old axis exactly."""

from __future__ import annotations

import math

import pytest

from sim.clock import ManualClock
from sim.motion import Axis, AxisConfig
from sim.physics.axis import AxisPhysicsConfig
from sim.physics.settling import Settling

CFG = AxisConfig("x", start=0.0, max_speed=400.0, max_accel=4000.0,
                 in_position_window=0.001, in_position_time=0.010)
RING = AxisPhysicsConfig(excitation=0.12, frequency_hz=40.0, damping_ratio=0.05)


def _axis(physics: AxisPhysicsConfig | None, config: AxisConfig = CFG) -> tuple[Axis, ManualClock]:
    clock = ManualClock()
    return Axis(config, clock, physics), clock


def _numeric_ringing(axis: Axis, t_end: float, dt: float = 2e-6) -> list[tuple[float, float]]:
    """x'' + 2 zeta w x' + w^2 x = -k a(t), integrated by velocity Verlet (independent of
    the closed form); a(t) from the axis's planned profile."""
    c = axis.physics
    w = 2 * math.pi * c.frequency_hz
    z = c.damping_ratio
    profile = axis._actual  # the planned motion the drive follows
    x = v = 0.0
    t = profile.t_start
    out: list[tuple[float, float]] = []
    n = int((t_end - t) / dt)
    for i in range(n):
        a = -c.excitation * profile.acceleration(t + dt / 2) - 2 * z * w * v - w * w * x
        v += a * dt
        x += v * dt
        t += dt
        if i % 500 == 0:
            out.append((t, x))
    return out


def test_ringing_matches_a_numerical_solution_of_the_mode() -> None:
    axis, _clock = _axis(RING)
    end = axis.move_to(10.0, 400.0, 4000.0, 4000.0)
    samples = _numeric_ringing(axis, end + 0.3)
    worst = max(abs(axis.position(t) - axis._actual.position(t) - x) for t, x in samples)
    assert worst < 5e-6  # mm: 0.3 % of the ~1.7 um ringing after this short move


def test_ringing_after_a_long_move_is_about_excitation_decel_over_w2_and_decays() -> None:
    axis, _clock = _axis(RING)
    end = axis.move_to(290.0, 400.0, 4000.0, 4000.0)  # 0.1 s of deceleration at the end
    w = 2 * math.pi * 40.0
    full = 0.12 * 4000.0 / w**2  # 7.6 um
    samples = _numeric_ringing(axis, end + 0.2)
    worst = max(abs(axis.position(t) - axis._actual.position(t) - x) for t, x in samples)
    assert worst < 2e-5
    peak = max(abs(axis.position(end + k * 1e-4) - 290.0) for k in range(250))
    # the ring of the deceleration's start, 4 periods earlier, has decayed to exp(-zeta w
    # 0.1 s) = 0.28 and cancels that part of the end's ring
    assert peak == pytest.approx(full * (1 - math.exp(-0.05 * w * 0.1)), rel=0.1)
    late = max(abs(axis.position(end + 0.3 + k * 1e-3) - 290.0) for k in range(25))
    assert late < peak * math.exp(-0.05 * w * 0.28)


def test_ringing_grows_with_the_deceleration() -> None:
    peaks = []
    for decel in (1000.0, 2000.0, 4000.0):
        axis, _ = _axis(RING)
        end = axis.move_to(290.0, 400.0, 4000.0, decel)
        peaks.append(max(abs(axis.position(end + k * 1e-4) - 290.0) for k in range(300)))
    assert peaks[0] < peaks[1] < peaks[2]
    assert peaks[2] / peaks[0] > 2.5


def test_in_position_only_inside_the_window_for_the_window_time() -> None:
    axis, clock = _axis(RING)
    end = axis.move_to(290.0, 400.0, 4000.0, 4000.0)
    clock.advance(end)
    assert not axis.in_position(end)  # ringing ~5.5 um against a 1 um window
    t = end
    while not axis.in_position(t):
        t += 1e-3
        assert t < end + 1.0, "never in position"
    # inside the window for the whole window time before, by a dense independent check
    for k in range(101):
        s = t - 0.010 * k / 100
        assert abs(axis.drive_position(s) - 290.0) <= 0.001 + 1e-9
    assert not axis.in_position(t - 2e-3)
    settle = Settling(RING).settle_time(4000.0, 0.001)  # bound for a lone deceleration
    assert 0.1 < t - end < settle + 0.010 + 0.002
    # the same axis without error models nor window time: in position when the move ends
    ideal, _ = _axis(None, AxisConfig("x", start=0.0, in_position_window=0.001))
    end2 = ideal.move_to(10.0, 400.0, 4000.0, 4000.0)
    assert not ideal.in_position(end2 - 1e-4) and ideal.in_position(end2)


def test_window_and_time_can_be_changed_and_are_checked() -> None:
    axis, _clock = _axis(RING)
    end = axis.move_to(10.0, 400.0, 4000.0, 4000.0)
    axis.set_in_position(window=0.05, time_s=0.0)
    assert axis.in_position(end + 1e-4)  # 50 um window: in at once
    assert axis.in_position_window == (0.05, 0.0)
    with pytest.raises(ValueError, match="window"):
        axis.set_in_position(window=-1.0)
    with pytest.raises(ValueError, match="time"):
        axis.set_in_position(time_s=math.nan)


def test_following_lag_is_seen_in_the_actual_position() -> None:
    axis, _clock = _axis(AxisPhysicsConfig(following_lag_s=0.0005))
    end = axis.move_to(100.0, 400.0, 4000.0, 4000.0)
    mid = end / 2  # cruising at 400 mm/s
    assert axis.velocity(mid) == pytest.approx(400.0)
    lag = axis.command_position(mid) - axis.drive_position(mid)
    assert lag == pytest.approx(0.2, rel=1e-6)  # 0.5 ms * 400 mm/s
    assert axis.position(end) == pytest.approx(100.0, abs=1e-12)


def test_backlash_lags_the_load_behind_the_motor_by_half_the_play() -> None:
    play = 0.004
    axis, clock = _axis(AxisPhysicsConfig(backlash=play))
    end = axis.move_to(10.0, 400.0, 4000.0, 4000.0)
    clock.advance(end + 0.01)
    assert axis.drive_position(clock.now()) == pytest.approx(10.0, abs=1e-12)  # encoder: motor
    assert axis.position(clock.now()) == pytest.approx(10.0 - play / 2, abs=1e-12)
    # a reversal smaller than the play leaves the load where it is (the dead band)
    end = axis.move_to(10.0 - play / 4, 100.0, 4000.0, 4000.0)
    clock.advance(end - clock.now() + 0.01)
    assert axis.position(clock.now()) == pytest.approx(10.0 - play / 2, abs=1e-12)
    # a full reversal puts the load on the other side of the motor
    end = axis.move_to(5.0, 400.0, 4000.0, 4000.0)
    clock.advance(end - clock.now() + 0.01)
    assert axis.position(clock.now()) == pytest.approx(5.0 + play / 2, abs=1e-12)
    assert axis.in_position(clock.now())  # the drive never sees it
    truth = axis.physics_truth()
    assert truth["backlash"]["play"] == play and "settling" not in truth


def test_a_move_during_ringing_rings_on_and_a_stop_rings_too() -> None:
    axis, clock = _axis(RING)
    end = axis.move_to(10.0, 400.0, 4000.0, 4000.0)
    clock.advance(end / 2)
    axis.stop(8000.0)
    t = clock.now()
    stop_end = axis._actual.t_end
    assert abs(axis.position(stop_end + 0.003) - axis._actual.final) > 1e-3  # hard stop rings
    assert axis.position(t) == pytest.approx(axis.position(t - 1e-9), abs=1e-6)  # continuous


def test_no_physics_is_the_old_axis_exactly() -> None:
    old, _clock_a = _axis(None)
    new, _clock_b = _axis(AxisPhysicsConfig())
    for axis in (old, new):
        axis.move_to(37.5, 300.0, 3000.0, 2000.0)
    for k in range(200):
        t = k * 0.002
        assert new.position(t) == old._actual.position(t)
        assert new.drive_position(t) == old._actual.position(t)
        assert new.in_position(t) == old.in_position(t)
    assert new.last_peak_speed() == pytest.approx(300.0)


def test_window_time_holds_in_position_back_without_error_models_too() -> None:
    axis, _clock = _axis(None)  # CFG: 10 ms window time
    end = axis.move_to(10.0, 400.0, 4000.0, 4000.0)
    assert not axis.in_position(end) and not axis.in_position(end + 0.009)
    assert axis.in_position(end + 0.010)
